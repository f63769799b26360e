"""Fusion benchmark: our dynamic and static fusion against pycolmap.stereo_fusion on the same depth maps.

The depth maps are a synthetic scene's exact GT depth plus relative Gaussian noise and a fraction
of gross outliers (``mvsrecon.synthetic.gt_workspace``), or with ``--depth planesweep`` the plane-sweep
estimator's maps; the same maps are written in COLMAP's dense layout for pycolmap. Every method
runs in its own subprocess so that peak memory (max RSS) is its own; the methods take turns
``--repeat`` times and the fastest and the median run are reported (start-up apart). Each cloud is scored against
the GT mesh: accuracy / completeness (mean, median) and precision / recall / F-score at each
``tau`` (fractions of the scene extent). Our methods run with ``--conf 0`` by default, because
pycolmap has no confidence input: the comparison is of the geometric checks alone.

    python bench/fusion.py [--views 10] [--size 320x240] [--noise 5e-4] [--outliers 0.05] [--threads 1]
    python bench/fusion.py --depth planesweep --views 12 --size 640x480 --kind room --threads 2 \
        --methods dynamic@0.5,static@0.5,torch:dynamic@0.5,pycolmap

Measured tables (with the machine) are in bench/README.md.

Recall is over the GT surface seen by at least ``--min-views`` cameras, so surface seen by one or
two views only (which our checks with ``min_views=2`` never keep) bounds it.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, machine_line, run_child, status_mb  # noqa: E402


def child(args) -> None:
    """Run one method once; print one JSON line with time and memory (and the start-up: the
    imports and, for ours, numba's first-call start-up, paid once per process and timed apart)."""
    ws, out = Path(args.ws), Path(args.out)
    t_start = time.perf_counter()
    if args.child == "pycolmap":
        import pycolmap

        startup = time.perf_counter() - t_start
        base = status_mb("VmRSS")
        opts = pycolmap.StereoFusionOptions()
        opts.num_threads = args.threads
        t0, c0 = time.perf_counter(), time.process_time()
        pycolmap.stereo_fusion(str(out), str(ws), input_type=args.input_type, output_type="PLY", options=opts)
    else:

        from mvsrecon.fusion import run_fusion

        if args.device == "cpu":
            from mvsrecon.fusion.kernels import warm_up

            warm_up()
        startup = time.perf_counter() - t_start
        base = status_mb("VmRSS")
        backend, conf = parse_method(args.child, args.conf)
        from mvsrecon.stage import marker_path

        marker_path(out).unlink(missing_ok=True)  # never skip: time a full run
        t0, c0 = time.perf_counter(), time.process_time()
        run_fusion(conf, ws, out, overwrite=True, device=args.device, threads=args.threads, backend=backend)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    peak = status_mb("VmHWM")  # ru_maxrss would carry the forking parent's peak over
    emit({"seconds": seconds, "cpu_seconds": cpu, "startup_seconds": startup, "peak_rss_mb": peak,
          "base_rss_mb": base})


def parse_method(spec: str, default_conf: float):
    """'[BACKEND:]METHOD[@CONF][+FIELD=VALUE...]' (e.g. 'torch:dynamic@0.5', 'static@0.5+min_views=1')
    -> (backend or 'auto', FusionConfig)."""
    import dataclasses

    from mvsrecon.fusion import FusionConfig

    backend, _, spec = spec.rpartition(":")
    spec, *options = spec.split("+")
    method, _, at = spec.partition("@")
    defaults = {f.name: f.default for f in dataclasses.fields(FusionConfig)}
    extra = {}
    for option in options:
        key, _, value = option.partition("=")
        if key not in defaults:
            raise SystemExit(f"unknown fusion option '{key}' in '{spec}'")
        kind = float if defaults[key] is None else type(defaults[key])  # voxel: None or a size
        extra[key] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
    conf = FusionConfig(method=method, conf=float(at) if at else default_conf, **extra)
    conf.validate()
    return backend or "auto", conf


def planesweep_workspace(scene_dir: Path, ws: Path, threads: int) -> Path:
    """The plane-sweep depth stage run on the rendered scene (its true cameras and sparse points)."""
    import torch

    from mvsrecon.depth.planesweep import PlaneSweepEstimator
    from mvsrecon.depth.stage import DepthConfig, run_depth
    from mvsrecon.pipeline.infer import load_scene_for_depth
    from mvsrecon.scene.prepare import PrepareConfig

    torch.set_num_threads(threads)
    scene, _ = load_scene_for_depth(scene_dir, PrepareConfig())
    run_depth(DepthConfig(estimator="planesweep", num_src=10), scene, ws, estimator=PlaneSweepEstimator())
    return ws


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--views", type=int, default=10)
    p.add_argument("--size", default="320x240")
    p.add_argument("--kind", default="objects")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", type=float, default=5e-4, help="relative Gaussian depth noise (sigma)")
    p.add_argument("--outliers", type=float, default=0.05, help="fraction of pixels with gross depth errors")
    p.add_argument("--conf", type=float, default=0.0, help="--conf of our fusion (a method may name its own: dynamic@0.5)")
    p.add_argument("--depth", default="gt", choices=["gt", "planesweep"],
                   help="fuse GT depth + noise + outliers, or the plane-sweep estimator's maps (true cameras)")
    p.add_argument("--threads", type=int, default=1, help="CPU threads of every method")
    p.add_argument("--device", default="cpu", help="torch device of our fusion (cpu, cuda)")
    p.add_argument("--repeat", type=int, default=5, help="runs per method (taking turns); the fastest is reported")
    p.add_argument("--taus", default="0.001,0.0025,0.01", help="F-score thresholds as fractions of the scene extent")
    p.add_argument("--methods", default="dynamic,static,pycolmap",
                   help="comma-separated: pycolmap, or ours as [BACKEND:]METHOD[@CONF][+FIELD=VALUE...] "
                        "(torch:dynamic@0.5: our torch backend, default: compiled kernels on the CPU; "
                        "static@0.5+min_views=1: a FusionConfig field set)")
    p.add_argument("--min-views", type=int, default=1,
                   help="recall over the GT surface seen by at least this many cameras (1: by any)")
    p.add_argument("--work", default=None, help="work folder (default: a temporary folder)")
    p.add_argument("--json", default=None, help="also write the results here")
    # child mode
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    p.add_argument("--ws", default=None, help=argparse.SUPPRESS)
    p.add_argument("--input-type", default="geometric", help=argparse.SUPPRESS)
    p.add_argument("--out", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        child(args)
        return

    import numpy as np
    from rich.console import Console
    from rich.table import Table

    from mvsrecon.eval import distance_metrics, load_ground_truth, point_distances
    from mvsrecon.synthetic import SyntheticConfig, run_synthetic
    from mvsrecon.synthetic.gt_workspace import gt_depth_workspace

    console = Console(width=240)
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench-fusion-"))
    w, h = (int(v) for v in args.size.lower().split("x"))
    scene_dir = work / f"scene-{args.kind}-{args.seed}-{args.views}-{w}x{h}"
    run_synthetic(SyntheticConfig(seed=args.seed, views=args.views, width=w, height=h, kind=args.kind), scene_dir)
    if args.depth == "gt":
        ws = work / f"ws-{scene_dir.name}-{args.noise:g}-{args.outliers:g}"
        gt_depth_workspace(scene_dir, ws, noise=args.noise, outliers=args.outliers, seed=args.seed + 1, colmap=True)
        input_type, what = "photometric", f"depth noise {args.noise:g}, outliers {args.outliers:.0%}"
    else:
        ws = planesweep_workspace(scene_dir, work / f"ws-{scene_dir.name}-planesweep", args.threads)
        input_type, what = "photometric", "plane-sweep depth (true cameras)"
    gt = load_ground_truth(scene_dir / "gt")
    taus = [float(t) for t in args.taus.split(",")]

    # the methods take turns, repeat after repeat, so that a change in the machine's load hits all alike
    methods = args.methods.split(",")
    outs = {m: work / "clouds" / ws.name / m.replace(":", "-") / "fused.ply" for m in methods}
    runs: dict[str, list[dict]] = {m: [] for m in methods}
    failed: set[str] = set()
    for _ in range(args.repeat):
        for method in methods:
            if method in failed:
                continue
            outs[method].parent.mkdir(parents=True, exist_ok=True)
            cmd = [__file__, "--child", method, "--ws", str(ws), "--out", str(outs[method]),
                   "--threads", str(args.threads), "--conf", str(args.conf), "--device", args.device,
                   "--input-type", input_type]
            r = run_child(cmd)
            if "error" in r:
                console.print(f"[red]{method} failed[/]\n{r['stderr'][-2000:]}")
                failed.add(method)
                continue
            runs[method].append(r)
    rows = []
    for method in methods:
        if not runs[method]:
            continue
        best = min(runs[method], key=lambda x: x["seconds"])
        acc, comp, _, _ = point_distances(outs[method], gt, exact_within=2 * max(taus) * gt.extent,
                                          min_views=args.min_views)
        scores = [distance_metrics(acc, comp, t * gt.extent) for t in taus]
        rows.append({"method": method, "runs": runs[method], "seconds": best["seconds"],
                     "median_seconds": float(np.median([x["seconds"] for x in runs[method]])),
                     "cpu_seconds": best["cpu_seconds"],
                     "startup_seconds": min(x["startup_seconds"] for x in runs[method]),
                     "peak_rss_mb": max(x["peak_rss_mb"] for x in runs[method]),
                     "base_rss_mb": min(x["base_rss_mb"] for x in runs[method]), "scores": scores})

    table = Table(title=f"fusion: {args.kind} scene, {args.views} views {w}x{h}, {what}, {args.threads} thread(s)")
    for col in ("method", "time s", "median s", "CPU s", "start-up s", "peak RSS MB", "points", "acc mean", "acc med", "comp mean"):
        table.add_column(col, justify="right")
    for t in taus:
        table.add_column(f"P/R/F @{t * 100:g}%", justify="right")
    for row in rows:
        s0 = row["scores"][0]
        label = row["method"].replace("@", " conf ").replace(":", " ").replace("+", " ")
        table.add_row(label if row["method"] == "pycolmap" else f"ours {label}",
                      f"{row['seconds']:.2f}", f"{row['median_seconds']:.2f}", f"{row['cpu_seconds']:.2f}",
                      f"{row['startup_seconds']:.2f}",
                      f"{row['peak_rss_mb']:.0f} (+{row['peak_rss_mb'] - row['base_rss_mb']:.0f})",
                      f"{s0['points']:,}", f"{s0['accuracy_mean']:.2e}", f"{s0['accuracy_median']:.2e}",
                      f"{s0['completeness_mean']:.2e}",
                      *[f"{100 * s['precision']:.1f}/{100 * s['recall']:.1f}/{100 * s['fscore']:.1f}"
                        for s in row["scores"]])
    console.print(table)
    import pycolmap

    info = f"{machine_line()}, pycolmap {pycolmap.__version__}"
    seen = "any camera" if args.min_views == 1 else f"at least {args.min_views} cameras"
    console.print(f"extent {gt.extent:.3f} (tau = fraction of it); recall over the GT surface seen by {seen}; "
                  f"machine: {info}")
    console.print("peak RSS: max resident memory of the method's process (+ above its state after imports); "
                  "start-up: imports (and numba's first-call start-up for ours), once per process, not in time s")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "machine": info, "extent": gt.extent,
                                               "rows": rows}, indent=2, default=str))


if __name__ == "__main__":
    main()
