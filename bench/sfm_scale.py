"""SfM at scale on rendered streets: exhaustive against vocabulary-tree matching, 25 to 400 views.

    python bench/sfm_scale.py                                  # 25,50,100,200,400 views, both matchers
    python bench/sfm_scale.py --views 25,50,100 --out /tmp/sfm_scale
    python bench/sfm_scale.py --views 400 --matchers vocabtree

Each size renders ``mvsrecon synthetic --kind street --views N --size 640x480`` once (cached
under ``--out``), then runs ``run_sfm`` with the defaults and ``--matcher exhaustive`` or
``vocabtree``, each in a fresh process (peak memory: the largest resident set of that process
and of the pycolmap child it starts). Exhaustive is skipped at a size where the previous size's
seconds per pair predict more than ``--exhaustive-limit-s`` of matching.

Per run it prints the seconds of every step (planning pairs = building the vocabulary and
retrieval), pairs matched, matching seconds per photo, registered fraction, and the poses
against the true cameras: rotations aligned by their chordal mean, centres by the best scale
and shift under that rotation; median and largest rotation error, the largest pairwise
(relative) rotation error over all pairs of registered photos (alignment-free: a bent walk
shows here), and the median / largest centre error as % of the walk's length.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, print_result, print_table, run_child, status_mb  # noqa: E402
from sfm import model_poses  # noqa: E402 - the registered poses of a model, as bench/sfm.py reads them


def _rot_angle(R: np.ndarray) -> np.ndarray:
    """Angles (deg) of rotation matrices (..., 3, 3)."""
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.degrees(np.arccos(np.clip((tr - 1) / 2, -1, 1)))


def pose_errors(est: dict[str, np.ndarray], gt: dict[str, np.ndarray]) -> dict:
    """Errors of world-to-camera poses ``est`` (4,4) against ``gt`` on their common names."""
    names = sorted(set(est) & set(gt))
    if len(names) < 3:
        return {}
    Re = np.stack([est[n][:3, :3] for n in names])  # N,3,3
    Rg = np.stack([gt[n][:3, :3] for n in names])
    Ce = np.stack([-est[n][:3, :3].T @ est[n][:3, 3] for n in names])  # N,3
    Cg = np.stack([-gt[n][:3, :3].T @ gt[n][:3, 3] for n in names])
    # R_est = R_gt Q for the world rotation Q (gt <- est): Q = chordal mean of R_gt^T R_est
    U, _, Vt = np.linalg.svd(np.einsum("nji,njk->ik", Rg, Re))
    Q = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    rot = _rot_angle(np.einsum("nij,kj,nlk->nil", Re, Q, Rg))  # R_est Q^T R_gt^T
    # centres: C_gt = s Q C_est + t
    a = Ce @ Q.T
    am, gm = a.mean(0), Cg.mean(0)
    s = float(np.sum((a - am) * (Cg - gm)) / np.sum((a - am) ** 2))
    centre = np.linalg.norm(s * (a - am) + gm - Cg, axis=1)
    walk = float(np.linalg.norm(Cg[-1] - Cg[0]))
    rel_e = np.einsum("nij,mkj->nmik", Re, Re)  # R_i R_j^T
    rel_g = np.einsum("nij,mkj->nmik", Rg, Rg)
    pair = _rot_angle(np.einsum("nmij,nmkj->nmik", rel_e, rel_g))
    return {"compared": len(names), "rot_median_deg": float(np.median(rot)), "rot_max_deg": float(rot.max()),
            "pair_rot_max_deg": float(pair.max()), "centre_median_pct": float(np.median(centre) / walk * 100),
            "centre_max_pct": float(centre.max() / walk * 100)}


def true_poses(scene: Path) -> dict[str, np.ndarray]:
    info = json.loads((scene / "gt" / "scene.json").read_text())
    return {c["name"]: np.array(c["T"]) for c in info["cameras"]}


def render(views: int, size: tuple[int, int], out: Path) -> Path:
    from mvsrecon.synthetic import SyntheticConfig, run_synthetic

    scene = out / f"street{views}"
    run_synthetic(SyntheticConfig(views=views, width=size[0], height=size[1], kind="street"), scene)
    return scene


def child(args) -> None:
    """One SfM run: prints its RESULT line."""
    from mvsrecon.sfm import SfMConfig, run_sfm

    scene, out = Path(args.scene), Path(args.sfm_out)
    import shutil

    shutil.rmtree(out, ignore_errors=True)
    conf = SfMConfig(matcher=args.matcher, num_neighbors=args.num_neighbors, cameras=args.cameras,
                     refine_principal_point=not args.no_refine_principal_point, mapper=args.mapper,
                     deterministic=not args.no_deterministic)
    start = time.perf_counter()
    s = run_sfm(conf, scene / "images", out)
    total = time.perf_counter() - start
    peak = max(status_mb("VmHWM"), resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0)
    emit({"views": s.images, "matcher": s.matcher, "total_s": total, "times": s.times, "pairs": s.planned_pairs,
          "verified": s.verified_pairs, "registered": s.registered, "peak_mb": peak,
          "reproj_px": s.mean_reprojection_error, "errors": pose_errors(model_poses(out / "sparse"), true_poses(scene)),
          "warnings": s.warnings})


def _step(r: dict, prefix: str) -> float:
    return sum(sec for name, sec in r["times"] if name.startswith(prefix))


def row(r: dict) -> str:
    e = r["errors"]
    n = r["views"]
    return (f"| {n} | {r['matcher']} | {_step(r, 'extracting'):.0f} | {_step(r, 'planning'):.1f} | "
            f"{_step(r, 'matching'):.0f} | {_step(r, 'matching') / n:.2f} | {_step(r, 'mapping'):.0f} | "
            f"{r['total_s']:.0f} | {r['pairs']} | {r['registered']}/{n} | {e.get('rot_median_deg', float('nan')):.3f} | "
            f"{e.get('rot_max_deg', float('nan')):.3f} | {e.get('pair_rot_max_deg', float('nan')):.3f} | "
            f"{e.get('centre_median_pct', float('nan')):.3f} | {e.get('centre_max_pct', float('nan')):.3f} | "
            f"{r['peak_mb']:.0f} |")


HEADER = ("| views | matcher | extract s | plan pairs s | match s | match s/photo | map s | total s | pairs | "
          "registered | rot median ° | rot max ° | pairwise rot max ° | centre median % | centre max % | peak MB |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--views", default="25,50,100,200,400")
    p.add_argument("--matchers", default="exhaustive,vocabtree")
    p.add_argument("--size", default="640x480")
    p.add_argument("--num-neighbors", type=int, default=20)
    p.add_argument("--out", default="/tmp/sfm_scale")
    p.add_argument("--exhaustive-limit-s", type=float, default=1800.0)
    p.add_argument("--cameras", default="auto", help="SfM --cameras: auto (the default), single or per-photo")
    p.add_argument("--no-refine-principal-point", action="store_true", help="SfM --no-refine-principal-point")
    p.add_argument("--mapper", default="incremental")
    p.add_argument("--no-deterministic", action="store_true", help="SfM --no-deterministic (mapping on every thread)")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--scene", help=argparse.SUPPRESS)
    p.add_argument("--sfm-out", help=argparse.SUPPRESS)
    p.add_argument("--matcher", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        child(args)
        return
    size = tuple(int(v) for v in args.size.lower().split("x"))
    out = Path(args.out)
    results, per_pair = [], None
    print(f"load before: {os.getloadavg()}", flush=True)
    for n in (int(v) for v in args.views.split(",")):
        t = time.perf_counter()
        scene = render(n, size, out)
        print(f"# street {n} views rendered/cached in {time.perf_counter() - t:.0f} s", flush=True)
        for m in args.matchers.split(","):
            if m == "exhaustive" and per_pair is not None and per_pair * n * (n - 1) / 2 > args.exhaustive_limit_s:
                print(f"# skip exhaustive at {n} views: ~{per_pair * n * (n - 1) / 2:.0f} s of matching predicted",
                      flush=True)
                continue
            held, fast = args.no_refine_principal_point, args.no_deterministic
            extra = ["--cameras", args.cameras, "--mapper", args.mapper] + \
                (["--no-refine-principal-point"] if held else []) + (["--no-deterministic"] if fast else [])
            tag = ("" if args.cameras == "auto" else f"_{args.cameras}") + ("_pp-held" if held else "") + \
                ("" if args.mapper == "incremental" else f"_{args.mapper}") + ("_threaded" if fast else "")
            r = run_child([__file__, "--child", "--scene", str(scene), "--sfm-out", str(out / f"sfm_{m}_{n}{tag}"),
                           "--matcher", m, "--num-neighbors", str(args.num_neighbors), *extra])
            if "error" in r:
                print(f"# {m} {n}: {r['error']}\n{r.get('stderr', '')}", flush=True)
                continue
            if m == "exhaustive":
                per_pair = _step(r, "matching") / max(r["pairs"], 1)
            r["matcher"] += tag.replace("_", " ")
            results.append(r)
            print_result(r, row)
    print_table(HEADER, results, row)


if __name__ == "__main__":
    main()
