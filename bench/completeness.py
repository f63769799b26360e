"""Completeness benchmark: where the plane sweep + fusion defaults lose recall against the ceiling.

For each synthetic ``--kinds`` scene and ``--seeds`` seed (12 views, 640x480, true cameras) two
depth workspaces are fused with the same fusion settings (``--methods``, default the defaults of
``mvsrecon fuse --conf 0.5``):

* **estimate**: the plane sweep as ``mvsrecon run`` runs it (the depth stage's defaults: 10 sources,
  ``PlaneSweepEstimator()``), on the scene's true cameras and sparse points (the prepare stage's
  defaults for view selection and depth ranges);
* **ceiling**: the scene's exact GT depth maps with confidence 1 (``gt_depth_workspace``, same
  view selection): what the fusion rule keeps when every depth is right.

Scores are those of ``mvsrecon eval points`` (:func:`mvsrecon.eval.point_distances`), measured
on one set S of GT surface samples per scene so that the two clouds and the breakdown share it:
``--samples`` points drawn uniformly on the GT mesh (seed 0), kept where at least one camera
sees them by its GT depth (the rule of ``eval points``,
:func:`mvsrecon.eval.ground_truth.camera_visibility`); ``eval points`` draws as many as the
cloud's density asks, with the same expectation. Reported: F at tau = 1 % and 0.5 % of the
scene extent, precision (exact distance to the mesh) and recall, and recall over the samples
that at least two cameras see (``eval points --min-views 2``).

**Breakdown** (at the first tau). A sample is *covered* by a cloud when a cloud point lies within
tau. For each sample and each camera that sees it, the estimate's pixel there (the nearest pixel
to the projection) is

* *low*: no depth, or confidence below the fusion's ``conf``;
* *wrong*: confidence >= ``conf`` and depth off that pixel's GT depth by more than 1 %;
* *good*: confidence >= ``conf`` and depth within 1 %.

``need`` is the number of views the fusion rule needs for a point: the reference and
``min_views`` agreeing sources. Every sample of S falls in exactly one of:

* *ceiling misses*: not covered by the ceiling (the fusion rule's own loss on exact depth);
* *lost* (covered by the ceiling, not by the estimate), by the first that applies:
  **few views**: seen by fewer than ``need`` cameras; **low confidence**: fewer than ``need``
  of its cameras have a confident pixel (low pixels left too few); **wrong depth**: at least
  ``need`` confident pixels but fewer than ``need`` good ones (wrong depths left too few);
  **rejected**: at least ``need`` good pixels, yet no point (the consistency check, or the
  marks of points already fused, turned right depths away);
* *covered by both*, and *gained* (covered by the estimate, not by the ceiling);

so that recall(estimate) = recall(ceiling) - lost + gained, each a fraction of S. The per-pixel
line gives the same three classes over every pixel with a GT depth (reference pixels).

    python bench/completeness.py                       # objects/room/facade x seeds 0,1,2
    python bench/completeness.py --kinds room --seeds 0 --methods dynamic@0.5 static@0.5+min_views=1
    python bench/completeness.py --kinds facade relief --seeds 0  # relief: deep window recesses

Methods are bench/fusion.py's ``METHOD[@CONF][+FIELD=VALUE...]`` (``default``: FusionConfig()).
The depth maps are cached under ``--work`` per scene and estimator settings. Measured tables are
in bench/README.md.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_line  # noqa: E402


def fusion_config(spec: str):
    """A FusionConfig from a bench/fusion.py method spec ('default': the fusion stage's defaults)."""
    from mvsrecon.fusion import FusionConfig

    if spec == "default":
        return FusionConfig()
    from fusion import parse_method  # bench/fusion.py

    return parse_method(spec, FusionConfig().conf)[1]


def views_needed(conf) -> int:
    """Views (the reference included) the fusion rule needs to keep a point."""
    return 1 + conf.min_views


PLANESWEEP: dict = {}
"""Plane-sweep settings that differ from the defaults (``--planesweep FIELD=VALUE ...``)."""


def estimator():
    """The plane sweep this run measures: the defaults, changed by :data:`PLANESWEEP`."""
    from mvsrecon.depth.planesweep import PlaneSweepEstimator

    return PlaneSweepEstimator(**PLANESWEEP)


def estimator_tag() -> str:
    """A short hash of the plane sweep's settings (the cache key of its depth maps)."""
    from mvsrecon.config import config_hash

    return config_hash(estimator().settings())[:10]


def prepare(work: Path, kind: str, seed: int, views: int, size: tuple[int, int], threads: int):
    """Render the scene and make both depth workspaces (cached) -> (scene dir, estimate ws, GT ws)."""
    import torch

    from mvsrecon.depth.stage import DepthConfig, run_depth
    from mvsrecon.pipeline.infer import load_scene_for_depth
    from mvsrecon.scene.prepare import PrepareConfig
    from mvsrecon.synthetic import SyntheticConfig, run_synthetic
    from mvsrecon.synthetic.gt_workspace import gt_depth_workspace

    w, h = size
    scene_dir = work / "scenes" / f"{kind}_s{seed}_{views}v_{w}x{h}"
    run_synthetic(SyntheticConfig(seed=seed, views=views, width=w, height=h, kind=kind), scene_dir)
    gt_ws = work / "ws" / scene_dir.name / "gt"
    if not (gt_ws / "scene.json").is_file():
        gt_depth_workspace(scene_dir, gt_ws)
    est_ws = work / "ws" / scene_dir.name / f"planesweep-{estimator_tag()}"
    torch.set_num_threads(threads)
    scene, _ = load_scene_for_depth(scene_dir, PrepareConfig())
    t0 = time.perf_counter()
    s = run_depth(DepthConfig(estimator="planesweep"), scene, est_ws, estimator=estimator())
    if s.computed:
        print(f"  depth: {len(s.computed)} views in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    return scene_dir, est_ws, gt_ws


def fuse(conf, ws: Path, threads: int) -> np.ndarray:
    """The fused cloud's points (N,3) of the depth workspace ``ws`` (in process, nothing written)."""
    from mvsrecon.depth.workspace import load
    from mvsrecon.fusion import fuse_scene

    points, _ = fuse_scene(conf, load(ws), ws, device="cpu", threads=threads)
    return np.asarray(points.xyz, np.float64)


class Surface:
    """The seen GT surface of a scene as the scores count it: ``samples`` points drawn uniformly
    on the GT mesh (seed 0), kept where at least one camera sees them by its GT depth (the rule of
    ``eval points``), with per camera which samples it sees and at which pixel (nearest)."""

    def __init__(self, gt, samples: int):
        from mvsrecon.eval import sample_mesh
        from mvsrecon.eval.ground_truth import camera_visibility
        from mvsrecon.io import read_pfm

        pts = sample_mesh(gt.points, gt.faces, samples, seed=0)
        seen_by = []
        for cam in gt.cameras:
            seen, xy = camera_visibility(pts, cam, read_pfm(gt.depth_dir / f"{cam['name']}.pfm"))
            seen_by.append((seen, xy))
        n_seen = np.sum([s for s, _ in seen_by], axis=0)
        keep = n_seen >= 1
        self.points, self.n_seen = pts[keep], n_seen[keep]
        self.views: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        for cam, (seen, xy) in zip(gt.cameras, seen_by):
            seen, xy = seen[keep], xy[keep]
            x = np.clip(np.rint(xy[seen, 0]), 0, int(cam["width"]) - 1).astype(np.int64)
            y = np.clip(np.rint(xy[seen, 1]), 0, int(cam["height"]) - 1).astype(np.int64)
            self.views[cam["name"]] = (np.flatnonzero(seen), y, x)


def scores(cloud: np.ndarray, gt, surface: Surface, taus: list[float]) -> tuple[dict, np.ndarray]:
    """F, P, R at each tau, R over the surface seen by >= 2 cameras at each tau; and the
    completeness distances (surface sample -> cloud)."""
    from mvsrecon.eval import distance_metrics, mesh_distances, nearest_distances

    near = 2 * max(taus) * gt.extent
    acc = mesh_distances(cloud, gt.points, gt.faces)
    comp = nearest_distances(surface.points, cloud, exact_within=near)
    out = {"points": int(len(cloud))}
    for t in taus:
        m = distance_metrics(acc, comp, t * gt.extent)
        out[f"f@{t:g}"] = m["fscore"]
        out[f"p@{t:g}"] = m["precision"]
        out[f"r@{t:g}"] = m["recall"]
        out[f"r2@{t:g}"] = float((comp[surface.n_seen >= 2] < t * gt.extent).mean())
    return out, comp


def pixel_classes(est_ws: Path, gt, conf_min: float) -> dict[str, np.ndarray]:
    """Per camera name: (H,W) int8 classes: -1 no GT depth, 0 low, 1 wrong, 2 good."""
    from mvsrecon.depth.workspace import confidence_path, depth_path
    from mvsrecon.io import read_pfm

    out = {}
    for cam in gt.cameras:
        name = cam["name"]
        g = read_pfm(gt.depth_dir / f"{name}.pfm").astype(np.float64)
        d = read_pfm(depth_path(est_ws, name)).astype(np.float64)
        c = read_pfm(confidence_path(est_ws, name)).astype(np.float64)
        confident = (d > 0) & (c >= conf_min)
        right = np.abs(d - g) <= 0.01 * np.maximum(g, 1e-12)
        cls = np.where(confident, np.where(right, 2, 1), 0)
        out[name] = np.where(g > 0, cls, -1).astype(np.int8)
    return out


def breakdown(comp_est: np.ndarray, comp_ceil: np.ndarray, surface: Surface, classes: dict, need: int,
              radius: float) -> dict:
    """The breakdown of the module docstring, as fractions of the seen surface samples."""
    n_conf = np.zeros(len(surface.points), np.int64)
    n_good = np.zeros(len(surface.points), np.int64)
    for name, (idx, y, x) in surface.views.items():
        c = classes[name][y, x]
        n_conf[idx] += c >= 1
        n_good[idx] += c == 2
    n_seen = surface.n_seen
    cov_e, cov_c = comp_est < radius, comp_ceil < radius
    lost = cov_c & ~cov_e
    few = lost & (n_seen < need)
    low = lost & ~few & (n_conf < need)
    wrong = lost & ~few & ~low & (n_good < need)
    rejected = lost & ~few & ~low & ~wrong
    N = float(len(n_seen))
    frac = lambda m: float(m.sum() / N)  # noqa: E731
    return {"samples": int(N), "need": need, "recall_ceiling": frac(cov_c), "recall_estimate": frac(cov_e),
            "ceiling_misses": frac(~cov_c), "ceiling_misses_few": frac(~cov_c & (n_seen < need)),
            "lost": frac(lost), "few_views": frac(few), "low_confidence": frac(low), "wrong_depth": frac(wrong),
            "rejected": frac(rejected), "gained": frac(cov_e & ~cov_c)}


def pixel_shares(classes: dict) -> dict:
    """Over every pixel with a GT depth, the fraction low / wrong / good."""
    counts = np.zeros(3)
    for cls in classes.values():
        counts += np.bincount(cls[cls >= 0].ravel(), minlength=3)[:3]
    tot = max(counts.sum(), 1.0)
    return {"low": counts[0] / tot, "wrong": counts[1] / tot, "good": counts[2] / tot}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kinds", nargs="+", default=["objects", "room", "facade"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--methods", nargs="+", default=["default"],
                    help="fusion settings: 'default' (FusionConfig()) or bench/fusion.py's METHOD[@CONF][+FIELD=VALUE]")
    ap.add_argument("--taus", default="0.01,0.005", help="F-score thresholds as fractions of the extent "
                                                         "(the first one is the breakdown's)")
    ap.add_argument("--samples", type=int, default=1_000_000, help="GT surface samples drawn per scene")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--planesweep", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="plane-sweep settings other than the defaults (values as JSON), e.g. min_std=0.005")
    ap.add_argument("--work", default="/tmp/mvsrecon_bench_completeness")
    ap.add_argument("--json", default=None, help="also write the rows here")
    args = ap.parse_args()
    for item in args.planesweep:
        field, _, value = item.partition("=")
        PLANESWEEP[field] = json.loads(value)

    from rich.console import Console
    from rich.table import Table

    from mvsrecon.eval import load_ground_truth

    work = Path(args.work)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    taus = [float(t) for t in args.taus.split(",")]
    rows = []
    for kind in args.kinds:
        for seed in args.seeds:
            print(f"{kind} seed {seed}", file=sys.stderr, flush=True)
            scene_dir, est_ws, gt_ws = prepare(work, kind, seed, args.views, size, args.threads)
            gt = load_ground_truth(scene_dir / "gt")
            surface = Surface(gt, args.samples)
            for spec in args.methods:
                conf = fusion_config(spec)
                est, comp_e = scores(fuse(conf, est_ws, args.threads), gt, surface, taus)
                ceil, comp_c = scores(fuse(conf, gt_ws, args.threads), gt, surface, taus)
                classes = pixel_classes(est_ws, gt, conf.conf)
                row = {"kind": kind, "seed": seed, "method": spec, "estimate": est, "ceiling": ceil,
                       "pixels": pixel_shares(classes), "breakdown": breakdown(
                           comp_e, comp_c, surface, classes, views_needed(conf), taus[0] * gt.extent)}
                rows.append(row)
                e, c = row["estimate"], row["ceiling"]
                print(f"  {spec}: F {e['f@0.01']:.4f} / ceiling {c['f@0.01']:.4f}", file=sys.stderr, flush=True)

    console = Console(width=240)
    t0 = f"{taus[0]:g}"
    for title, per_seed in (("per seed", True), ("mean over seeds", False)):
        t = Table(title=f"completeness ({title}): estimate (plane sweep) vs ceiling (exact GT depth), same fusion")
        for col in ("kind", "seed", "fusion", *[f"F@{100 * x:g}% est / ceil (ratio)" for x in taus],
                    f"P@{100 * taus[0]:g}%", f"R@{100 * taus[0]:g}% est / ceil", "R≥2 cams est / ceil", "points"):
            t.add_column(col, justify="right")
        groups: dict = {}
        for r in rows:
            groups.setdefault((r["kind"], r["seed"] if per_seed else "mean", r["method"]), []).append(r)
        for (kind, seed, spec), rs in groups.items():
            m = lambda who, key: float(np.mean([r[who][key] for r in rs]))  # noqa: E731
            t.add_row(kind, str(seed), spec,
                      *[f"{m('estimate', f'f@{x:g}'):.4f} / {m('ceiling', f'f@{x:g}'):.4f} "
                        f"({m('estimate', f'f@{x:g}') / m('ceiling', f'f@{x:g}'):.3f})" for x in taus],
                      f"{m('estimate', f'p@{t0}'):.4f}",
                      f"{m('estimate', f'r@{t0}'):.4f} / {m('ceiling', f'r@{t0}'):.4f}",
                      f"{m('estimate', f'r2@{t0}'):.4f} / {m('ceiling', f'r2@{t0}'):.4f}",
                      f"{m('estimate', 'points'):,.0f}")
        console.print(t)
        b = Table(title=f"recall breakdown ({title}), fractions of the seen GT surface at tau = {100 * taus[0]:g} %")
        for col in ("kind", "seed", "fusion", "need", "R ceil", "ceil misses (< need)", "lost", "few views",
                    "low conf", "wrong depth", "rejected", "gained", "R est", "pixels low / wrong / good"):
            b.add_column(col, justify="right")
        for (kind, seed, spec), rs in groups.items():
            m = lambda key: float(np.mean([r["breakdown"][key] for r in rs]))  # noqa: E731
            px = lambda key: float(np.mean([r["pixels"][key] for r in rs]))  # noqa: E731
            b.add_row(kind, str(seed), spec, str(rs[0]["breakdown"]["need"]), f"{m('recall_ceiling'):.4f}",
                      f"{m('ceiling_misses'):.4f} ({m('ceiling_misses_few'):.4f})", f"{m('lost'):.4f}",
                      f"{m('few_views'):.4f}", f"{m('low_confidence'):.4f}", f"{m('wrong_depth'):.4f}",
                      f"{m('rejected'):.4f}", f"{m('gained'):.4f}", f"{m('recall_estimate'):.4f}",
                      f"{px('low'):.3f} / {px('wrong'):.3f} / {px('good'):.3f}")
        console.print(b)
    console.print(f"estimator settings {estimator_tag()}; machine: {machine_line(args.threads)}")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "estimator": estimator_tag(), "rows": rows},
                                              indent=2, default=str))


if __name__ == "__main__":
    main()
