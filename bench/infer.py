"""Depth-stage benchmark: peak memory and time of ``run_depth`` over a whole workspace.

Shows that the depth stage's memory is bounded in the number of source views and in the
number of views of the workspace. One rendered ``objects`` scene (``--views`` views, true
cameras and sparse points from the generator) is the workspace; the rows with fewer views use
an evenly spaced subset of it, prepared again (depth ranges, view selection) as ``mvsrecon
infer`` prepares a workspace. Each (views, sources) configuration runs the whole stage in its
own subprocess (images loaded lazily through the stage's bounded cache, every output written),
so its peak (VmHWM) is its own; "base" is the process after imports and reading the scene.

    python bench/infer.py                                           # planesweep, 10 and 40 views, 4/10/20 sources
    python bench/infer.py --estimator mvsformer-p --view-counts 10 40 --sources 4 20
    python bench/infer.py --size 640x480 --threads 2 --json infer.json

MVSFormer rows use ``--weights`` or, without it, random weights in the official key layout
(time and memory do not depend on the values).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, machine_line, run_child, status_mb  # noqa: E402


def random_weights(variant: str, path: Path) -> Path:
    import torch

    from mvsrecon.model import build_mvsformer, ours_to_official

    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(0)
        torch.save(ours_to_official(build_mvsformer(variant).state_dict(), variant), path)
    return path


def subset(scene, n: int):
    """An evenly spaced subset of ``n`` views of ``scene`` (sources and ranges to be recomputed)."""
    import numpy as np

    from mvsrecon.scene.model import Scene

    keep = sorted({int(round(i)) for i in np.linspace(0, len(scene.views) - 1, n)})
    views = [scene.views[i] for i in keep]
    for v in views:
        v.sources, v.depth_range = [], None
    return Scene(views=views, points=scene.points, point_colors=scene.point_colors, root=scene.root)


def child(args) -> None:
    import torch

    from mvsrecon.depth.factory import make_estimator
    from mvsrecon.depth.stage import DepthConfig, run_depth
    from mvsrecon.scene.importer import import_workspace
    from mvsrecon.scene.prepare import PrepareConfig, prepare_scene

    torch.set_num_threads(args.threads)
    scene = import_workspace(args.scene)
    if args.n_views < len(scene.views):
        scene = subset(scene, args.n_views)
    prepare_scene(scene, PrepareConfig(num_src=args.n_sources))
    estimator = make_estimator(args.estimator, device=args.device, weights=args.weights)
    base = status_mb("VmRSS")
    out = Path(args.out)
    t0, c0 = time.perf_counter(), time.process_time()
    run_depth(DepthConfig(estimator=args.estimator, num_src=args.n_sources), scene, out, estimator=estimator,
              overwrite=True)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    records = [json.loads(p.read_text()) for p in sorted((out / "views").glob("*.json"))]
    emit({"views": len(scene.views), "sources": args.n_sources, "depth_maps": len(records),
          "sources_used": sum(len(r["sources"]) for r in records) / max(len(records), 1),
          "seconds": seconds, "cpu_seconds": cpu, "view_seconds": [r["seconds"] for r in records],
          "peak_mb": status_mb("VmHWM"), "base_mb": base})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--estimator", default="planesweep", help="planesweep, mvsformer or mvsformer-p")
    ap.add_argument("--weights", default=None, help="MVSFormer checkpoint (default: random weights)")
    ap.add_argument("--size", default="320x240", help="WxH of the rendered views")
    ap.add_argument("--views", type=int, default=40, help="views of the rendered scene")
    ap.add_argument("--view-counts", nargs="+", type=int, default=[10, 40], help="workspace sizes to run")
    ap.add_argument("--sources", nargs="+", type=int, default=[4, 10, 20], help="numbers of source views")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--work", default="/tmp/mvsrecon_bench_infer")
    ap.add_argument("--json", default=None, help="also write the rows here")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--scene", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    ap.add_argument("--n-views", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--n-sources", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return

    from rich.console import Console
    from rich.table import Table

    from cli.progress import ProgressView
    from mvsrecon.synthetic import SyntheticConfig, run_synthetic

    work = Path(args.work)
    w, h = (int(v) for v in args.size.lower().split("x"))
    scene = work / f"objects-{args.seed}-{args.views}-{w}x{h}"
    with ProgressView(Console(stderr=True)) as view:
        run_synthetic(SyntheticConfig(seed=args.seed, views=args.views, width=w, height=h), scene, progress=view)
    weights = args.weights
    if args.estimator != "planesweep" and weights is None:
        weights = str(random_weights(args.estimator, work / f"random-{args.estimator}.pth"))
    configs = []
    for n in args.view_counts:
        for s in args.sources:
            cfg = (min(n, args.views), min(s, min(n, args.views) - 1))
            if cfg not in configs:
                configs.append(cfg)
    console = Console(width=160)
    rows = []
    for n, s in configs:
        console.print(f"running {n} views x {s} sources ...")
        cmd = [__file__, "--child", "--scene", str(scene), "--out", str(work / "out" / f"{args.estimator}-{n}-{s}"),
               "--n-views", str(n), "--n-sources", str(s), "--estimator", args.estimator,
               "--threads", str(args.threads), "--device", args.device]
        if weights:
            cmd += ["--weights", weights]
        r = run_child(cmd, threads=args.threads)
        if "error" in r:
            console.print(f"[red]{n} views x {s} sources failed: {r['error']}[/]\n{r['stderr']}")
            continue
        rows.append(r)

    t = Table(title=f"depth stage ({args.estimator}), objects scene {w}x{h}, seed {args.seed}, "
                    f"{args.threads} thread(s), device {args.device}")
    for col in ("views", "sources", "depth maps", "total s", "s / view (median)", "CPU s", "base MB", "peak MB",
                "peak - base MB"):
        t.add_column(col, justify="right")
    for r in rows:
        vs = sorted(r["view_seconds"])
        t.add_row(str(r["views"]), f"{r['sources']} ({r['sources_used']:.1f} used)", str(r["depth_maps"]),
                  f"{r['seconds']:.1f}", f"{vs[len(vs) // 2]:.2f}" if vs else "-", f"{r['cpu_seconds']:.1f}",
                  f"{r['base_mb']:.0f}", f"{r['peak_mb']:.0f}", f"{r['peak_mb'] - r['base_mb']:.0f}")
    console.print(t)
    console.print(f"machine: {machine_line(args.threads)}")
    console.print("peak: VmHWM of the stage's own process; base: its resident memory after imports, reading the "
                  "scene and building the estimator")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "machine": machine_line(args.threads),
                                               "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
