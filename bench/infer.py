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
    python bench/infer.py --estimator mvsformer --views 20 --view-counts 20 --sources 10 \
        --size 1536x1152 --device cuda --precisions fp32 fp16 bf16      # GPU busy share, precision errors

MVSFormer rows use ``--weights`` or, without it, random weights in the official key layout
(time and memory do not depend on the values). With several ``--precisions`` each later one's
depth maps are compared with the first's. "busy" is the share of wall time the device spent
inside a view's estimate, from CUDA events around each estimate (the host clock on the CPU): it
shows whether loading and writing keep the device waiting between views, not gaps inside a
forward.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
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


class DeviceClock:
    """Spans of device work: CUDA events on a GPU (timestamps on the device's own timeline), the host
    clock on the CPU. ``span()`` -> an opaque mark pair; ``seconds(a, b)`` between two marks."""

    def __init__(self, device: str):
        import torch

        self.cuda = torch.device(device).type == "cuda"
        self.torch = torch

    def mark(self):
        if not self.cuda:
            return time.perf_counter()
        event = self.torch.cuda.Event(enable_timing=True)
        event.record()
        return event

    def seconds(self, a, b) -> float:
        if not self.cuda:
            return b - a
        b.synchronize()
        return a.elapsed_time(b) / 1000.0


class TimedEstimator:
    """An estimator whose every ``estimate`` is bracketed by two device marks (the view's device span)."""

    def __init__(self, inner, clock: DeviceClock):
        self.inner, self.clock, self.name, self.spans = inner, clock, inner.name, []
        if hasattr(inner, "prefetch"):
            self.prefetch = inner.prefetch

    def settings(self):
        return self.inner.settings()

    def estimate(self, ref, sources, depth_range):
        start = self.clock.mark()
        try:
            return self.inner.estimate(ref, sources, depth_range)
        finally:
            self.spans.append((start, self.clock.mark()))


def utilisation(clock: DeviceClock, spans: list, start, end) -> dict[str, float]:
    """Share of wall time the device was busy with a view: over the whole stage (``start``..``end``) and
    over the views (first view's start to last view's end: without the stage's set-up and export)."""
    busy = sum(clock.seconds(a, b) for a, b in spans)
    stage = clock.seconds(start, end)
    views = clock.seconds(spans[0][0], spans[-1][1]) if spans else 0.0
    return {"device_busy_s": busy, "device_stage_s": stage, "device_views_s": views,
            "utilisation_stage": busy / stage if stage else 0.0, "utilisation_views": busy / views if views else 0.0}


def enlarged(scene, factor: int):
    """``scene`` with every view ``factor`` times larger (K scaled): the depth stage's image cache
    enlarges the rendered images as it loads them, a cheap stand-in for a large render."""
    import torch

    from mvsrecon.geometry.warp import resize_intrinsics
    from mvsrecon.scene.model import Scene

    views = []
    for v in scene.views:
        size = (v.width * factor, v.height * factor)
        K = resize_intrinsics(torch.from_numpy(v.K), (v.width, v.height), size).numpy()
        views.append(replace(v, width=size[0], height=size[1], K=K))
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
    if args.upsample > 1:
        scene = enlarged(scene, args.upsample)
    prepare_scene(scene, PrepareConfig(num_src=args.n_sources))
    kw = {"precision": args.precision} if args.estimator != "planesweep" else {}
    clock = DeviceClock(args.device)
    estimator = TimedEstimator(make_estimator(args.estimator, device=args.device, weights=args.weights, **kw), clock)
    base = status_mb("VmRSS")
    out = Path(args.out)
    t0, c0 = time.perf_counter(), time.process_time()
    start = clock.mark()
    run_depth(DepthConfig(estimator=args.estimator, num_src=args.n_sources), scene, out, estimator=estimator,
              overwrite=True)
    end = clock.mark()
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    records = [json.loads(p.read_text()) for p in sorted((out / "views").glob("*.json"))]
    device = torch.device(args.device)
    emit({"views": len(scene.views), "sources": args.n_sources, "depth_maps": len(records),
          "sources_used": sum(len(r["sources"]) for r in records) / max(len(records), 1),
          "seconds": seconds, "cpu_seconds": cpu, "view_seconds": [r["seconds"] for r in records],
          "policies": sorted({r["info"].get("source_features", "-") for r in records}),
          "precision": args.precision if args.estimator != "planesweep" else "-", "out": str(out),
          "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU",
          "peak_mb": status_mb("VmHWM"), "base_mb": base,
          "cuda_peak_mb": torch.cuda.max_memory_allocated(device) / 2 ** 20 if device.type == "cuda" else None,
          **utilisation(clock, estimator.spans, start, end)})


def depth_error(a: Path, b: Path) -> dict[str, float]:
    """Relative depth error of the maps in ``b`` against those in ``a`` over the pixels valid in both:
    median, 99th percentile, share above 1 %; and the share of ``a``'s valid pixels that ``b`` lost."""
    import numpy as np

    from mvsrecon.io.pfm import read_pfm

    rel, lost, valid = [], 0, 0
    for p in sorted((a / "depth").glob("*.pfm")):
        da, db = read_pfm(p), read_pfm(b / "depth" / p.name)
        both = (da > 0) & (db > 0)
        rel.append(np.abs(db[both].astype(np.float64) - da[both]) / da[both])
        lost, valid = lost + int(((da > 0) & ~(db > 0)).sum()), valid + int((da > 0).sum())
    r = np.concatenate(rel) if rel else np.zeros(1)
    return {"median": float(np.median(r)), "p99": float(np.quantile(r, 0.99)), "over_1pct": float((r > 0.01).mean()),
            "lost": lost / max(valid, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--estimator", default="planesweep", help="planesweep, mvsformer or mvsformer-p")
    ap.add_argument("--weights", default=None, help="MVSFormer checkpoint (default: random weights)")
    ap.add_argument("--size", default="320x240", help="WxH of the views")
    ap.add_argument("--upsample", type=int, default=1,
                    help="render at --size / N and enlarge the images as they load (large sizes render slowly)")
    ap.add_argument("--views", type=int, default=40, help="views of the rendered scene")
    ap.add_argument("--view-counts", nargs="+", type=int, default=[10, 40], help="workspace sizes to run")
    ap.add_argument("--sources", nargs="+", type=int, default=[4, 10, 20], help="numbers of source views")
    ap.add_argument("--precisions", nargs="+", default=["auto"], choices=["auto", "fp32", "bf16", "fp16"],
                    help="MVSFormer's arithmetic; with several, each later one's depth is compared with the first's")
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
    ap.add_argument("--precision", default="auto", help=argparse.SUPPRESS)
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
    rw, rh = w // args.upsample, h // args.upsample
    scene = work / f"objects-{args.seed}-{args.views}-{rw}x{rh}"
    with ProgressView(Console(stderr=True)) as view:
        run_synthetic(SyntheticConfig(seed=args.seed, views=args.views, width=rw, height=rh), scene, progress=view)
    weights = args.weights
    if args.estimator != "planesweep" and weights is None:
        weights = str(random_weights(args.estimator, work / f"random-{args.estimator}.pth"))
    precisions = args.precisions if args.estimator != "planesweep" else ["auto"]
    configs = []
    for n in args.view_counts:
        for s in args.sources:
            cfg = (min(n, args.views), min(s, min(n, args.views) - 1))
            if cfg not in configs:
                configs.append(cfg)
    console = Console(width=200)
    rows = []
    for n, s in configs:
        for precision in precisions:
            console.print(f"running {n} views x {s} sources, precision {precision} ...")
            out = work / "out" / f"{args.estimator}-{n}-{s}-{precision}"
            cmd = [__file__, "--child", "--scene", str(scene), "--out", str(out), "--n-views", str(n),
                   "--n-sources", str(s), "--estimator", args.estimator, "--threads", str(args.threads),
                   "--device", args.device, "--precision", precision, "--upsample", str(args.upsample)]
            if weights:
                cmd += ["--weights", weights]
            r = run_child(cmd, threads=args.threads)
            if "error" in r:
                console.print(f"[red]{n} views x {s} sources ({precision}) failed: {r['error']}[/]\n{r['stderr']}")
                continue
            first = next((q for q in rows if (q["views"], q["sources"]) == (n, s)), None)
            if first is not None:
                r["error_vs"] = {"precision": first["precision"], **depth_error(Path(first["out"]), out)}
            rows.append(r)

    t = Table(title=f"depth stage ({args.estimator}), objects scene {w}x{h}"
                    f"{f' (rendered at {rw}x{rh}, enlarged)' if args.upsample > 1 else ''}, seed {args.seed}, "
                    f"{args.threads} thread(s), device {args.device}")
    for col in ("views", "sources", "precision", "policy", "depth maps", "total s", "s / view (median)", "CPU s",
                "base MB", "peak MB", "GPU MB", "busy (stage)", "busy (views)", "device"):
        t.add_column(col, justify="right")
    for r in rows:
        vs = sorted(r["view_seconds"])
        t.add_row(str(r["views"]), f"{r['sources']} ({r['sources_used']:.1f} used)", r["precision"],
                  ",".join(r["policies"]), str(r["depth_maps"]), f"{r['seconds']:.1f}",
                  f"{vs[len(vs) // 2]:.2f}" if vs else "-", f"{r['cpu_seconds']:.1f}", f"{r['base_mb']:.0f}",
                  f"{r['peak_mb']:.0f}", f"{r['cuda_peak_mb']:.0f}" if r["cuda_peak_mb"] is not None else "-",
                  f"{100 * r['utilisation_stage']:.1f} %", f"{100 * r['utilisation_views']:.1f} %", r["device_name"])
    console.print(t)
    compared = [r for r in rows if "error_vs" in r]
    if compared:
        t = Table(title="depth against the first precision (pixels valid in both)")
        for col in ("views", "sources", "precision", "against", "median rel.", "99th pct rel.", "> 1 %",
                    "valid lost", "device"):
            t.add_column(col, justify="right")
        for r in compared:
            e = r["error_vs"]
            t.add_row(str(r["views"]), str(r["sources"]), r["precision"], e["precision"], f"{e['median']:.2e}",
                      f"{e['p99']:.2e}", f"{100 * e['over_1pct']:.2f} %", f"{100 * e['lost']:.2f} %",
                      r["device_name"])
        console.print(t)
    console.print(f"machine: {machine_line(args.threads)}")
    console.print("peak: VmHWM of the stage's own process; base: its resident memory after imports, reading the "
                  "scene and building the estimator; busy: the share of wall time inside a view's estimate, timed "
                  "on the device (CUDA events; host clock on the CPU), over the whole stage and from the first "
                  "view's start to the last view's end")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "machine": machine_line(args.threads),
                                               "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
