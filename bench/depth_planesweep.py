"""Plane-sweep depth benchmark: time per view, peak memory and accuracy on rendered scenes,
for the compiled kernels (the CPU default) and the tensor path (the CUDA path, on the CPU here).

Each run is its own subprocess (``--threads`` threads), so its peak memory (VmHWM from
/proc/self/status, which includes reading the scene) is its own; the start-up (imports, numba's
cache) is timed apart. The backends take turns, size after size and repeat after repeat, so that
a change in the machine's load hits both alike; every row carries the 1-minute load average at
its start. With ``--load`` every configuration runs a second time beside one CPU-bound process
(a busy loop) on the same cores: how much a competing job slows the estimator (with
``--threads`` cores and one busy process, a fair scheduler leaves the estimator ``threads / (threads
+ 1)`` of them). The children run on the first ``--threads`` cores (``os.sched_setaffinity``), so
the contention is the same on any machine. ``--omp-wait-policy`` is the children's
``OMP_WAIT_POLICY`` (default PASSIVE, as the CLI should run: otherwise torch's idle OpenMP
threads spin, and on a busy machine take the cores from the threads doing the work).

The scenes are the synthetic generator's ``objects`` scenes (``--views`` views, cached under
``--work``), prepared as the pipeline prepares them (depth ranges from the sparse points, MVSNet
view selection with ``--sources`` sources); the reference is the middle view. Sizes above 1 MP
are rendered smaller and enlarged (``--upsample``, see :func:`scene_case`). Accuracy is against
the exact GT depth: the coverage kept at ``conf >= 0.5`` (fraction of GT pixels), the median
relative error of those pixels, of all pixels, and the fraction of all pixels within 1 %.

    python bench/depth_planesweep.py [--sizes 640x480 1152x864 3072x2048] [--sources 10] [--threads 2] [--load]
    python bench/depth_planesweep.py --sizes 640x480 --backends torch kernels --repeat 3
    python bench/depth_planesweep.py --calibrate     # refit the confidence model (see below)
    python bench/depth_planesweep.py --profile --sizes 640x480 [--repeat 3]  # time per operation

``--profile`` runs the estimator in this process (``--threads`` threads, after one warm-up
estimate) with a timer around each of the plane sweep's steps (the module's functions and each
kind of compiled kernel, nested: a kernel's time is inside its caller's) and prints their seconds
per view, the stages' times and the machine's load.

``--calibrate`` renders ``objects``, ``room`` and ``facade`` scenes (640x480 and 320x240) with
seeds that the tests and bench/completeness.py do not use, runs the estimator, and fits the
logistic model of :func:`mvsrecon.depth.planesweep.calibrated_confidence` (label: relative error
< 1 %) by Newton's method; it prints the model (to paste into ``CONFIDENCE_MODEL``) and a
reliability table on the tests' scenes (seeds 0 and 1).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, machine_line, run_child, status_mb  # noqa: E402


def scene_case(work: Path, kind: str, seed: int, views: int, size: tuple[int, int], num_src: int,
               upsample: int = 1):
    """Render (cached) and prepare a synthetic scene -> (ViewData list, gt depths, prepared views).

    ``upsample`` > 1 renders at ``size / upsample`` and enlarges the images (bicubic) and GT depth
    (nearest) to ``size`` with K scaled to match: a cheap stand-in for a large render, for
    memory and time at sizes the renderer would take long to make (the texture is blurrier).
    """
    import cv2
    import torch

    from mvsrecon.depth.base import ViewData
    from mvsrecon.geometry.warp import resize_intrinsics
    from mvsrecon.io import read_image, read_pfm
    from mvsrecon.scene.io import load_scene
    from mvsrecon.scene.prepare import PrepareConfig, prepare_scene
    from mvsrecon.synthetic import SyntheticConfig, run_synthetic

    small = (size[0] // upsample, size[1] // upsample)
    out = work / f"{kind}_s{seed}_{views}v_{small[0]}x{small[1]}"
    run_synthetic(SyntheticConfig(seed=seed, views=views, width=small[0], height=small[1], kind=kind), out)
    scene = load_scene(out / "sparse", out / "images")
    prepare_scene(scene, PrepareConfig(num_src=num_src))
    data, gts = [], []
    for v in scene.views:
        img, gt, K = read_image(v.image_path), read_pfm(out / "gt" / "depth" / f"{v.name}.pfm"), v.K
        if upsample > 1:
            img = cv2.resize(img, size, interpolation=cv2.INTER_CUBIC)
            gt = cv2.resize(gt, size, interpolation=cv2.INTER_NEAREST)
            K = resize_intrinsics(torch.from_numpy(K), small, size).numpy()
        data.append(ViewData(image=img, K=K, T=v.T, name=v.name))
        gts.append(gt)
    return data, gts, scene.views


def accuracy(depth: np.ndarray, conf: np.ndarray, gt: np.ndarray) -> dict:
    valid = gt > 0
    rel = np.abs(depth - gt) / np.maximum(gt, 1e-12)
    keep = valid & (conf >= 0.5)
    return {
        "coverage_at_0.5": float(keep.sum() / max(valid.sum(), 1)),
        "median_rel_err_kept": float(np.median(rel[keep])) if keep.any() else float("nan"),
        "median_rel_err_all": float(np.median(rel[valid])),
        "within_1pct_all": float((rel[valid] < 0.01).mean()),
    }


# ----------------------------------------------------------------------------- speed table


def upsample_for(size: tuple[int, int], arg: str) -> int:
    """``--upsample``: a number, or "auto": the smallest power of two that renders at most 1 MP."""
    if arg != "auto":
        return int(arg)
    n = 1
    while size[0] * size[1] / (n * n) > 1.0e6 and size[0] % (2 * n) == 0 and size[1] % (2 * n) == 0:
        n *= 2
    return n


def loadavg() -> float:
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")


def child(args) -> None:
    if args.cpus and hasattr(os, "sched_setaffinity"):  # before torch starts its thread pool
        os.sched_setaffinity(0, {int(c) for c in args.cpus.split(",")})
    t_start = time.perf_counter()
    import torch

    from mvsrecon.depth.planesweep import PlaneSweepEstimator

    torch.set_num_threads(args.threads)
    if args.backend == "kernels":
        from mvsrecon.depth.planesweep_kernels import warm_up

        warm_up()
    startup = time.perf_counter() - t_start
    w, h = (int(x) for x in args.child.split("x"))
    data, gts, views = scene_case(Path(args.work), "objects", args.seed, args.views, (w, h), args.sources,
                                  upsample_for((w, h), args.upsample))
    ref = len(views) // 2
    srcs = [data[i] for i, _ in views[ref].sources]
    est = PlaneSweepEstimator(backend=args.backend, **planesweep_settings(args.planesweep))
    load = loadavg()
    t0, c0 = time.perf_counter(), time.process_time()
    res = est.estimate(data[ref], srcs, views[ref].depth_range)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    out = {"size": args.child, "backend": args.backend, "sources": len(srcs), "seconds": seconds, "cpu_seconds": cpu,
           "startup_s": startup, "peak_rss_mb": status_mb("VmHWM"), "load_at_start": load,
           "stages": res.info["stages"], **accuracy(res.depth, res.confidence, gts[ref])}
    emit(out)


def planesweep_settings(items: list[str]) -> dict:
    """``--planesweep FIELD=VALUE ...`` (values as JSON) -> PlaneSweepEstimator keyword arguments."""
    out = {}
    for item in items:
        field, _, value = item.partition("=")
        out[field] = json.loads(value)
    return out


def busy_process(cpu: int | None) -> subprocess.Popen:
    """One CPU-bound process (a busy loop), on core ``cpu`` when given."""
    p = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(p.pid, {cpu})
    return p


def table(args) -> None:
    from rich.console import Console
    from rich.table import Table

    cores = None
    if hasattr(os, "sched_getaffinity"):
        allowed = sorted(os.sched_getaffinity(0))
        cores = allowed[:args.threads] if len(allowed) >= args.threads else allowed
    env = {"OMP_WAIT_POLICY": args.omp_wait_policy} if args.omp_wait_policy else {}
    for size in args.sizes:  # render (cached) before anything is timed
        w, h = (int(x) for x in size.split("x"))
        scene_case(Path(args.work), "objects", args.seed, args.views, (w, h), args.sources,
                   upsample_for((w, h), args.upsample))
    rows = []
    for rep in range(args.repeat):
        for size in args.sizes:
            for loaded in ([False, True] if args.load else [False]):
                for backend in args.backends:
                    cmd = [__file__, "--child", size, "--backend", backend, "--work", args.work,
                           "--threads", str(args.threads), "--sources", str(args.sources), "--views", str(args.views),
                           "--seed", str(args.seed), "--upsample", args.upsample,
                           "--cpus", ",".join(map(str, cores or [])), "--planesweep", *args.planesweep]
                    busy = busy_process(cores[0] if cores else None) if loaded else None
                    try:
                        r = run_child(cmd, threads=args.threads, env=env)
                    finally:
                        if busy is not None:
                            busy.kill()
                            busy.wait()
                    if "error" in r:
                        print(r["stderr"], file=sys.stderr)
                        raise SystemExit(f"child for {size} {backend} failed")
                    r["loaded"] = loaded
                    rows.append(r)
                    print(f"{size} {backend}{' + busy process' if loaded else ''}: {r['seconds']:.2f} s, "
                          f"{r['peak_rss_mb']:.0f} MB, load {r['load_at_start']:.1f}", file=sys.stderr, flush=True)
    policy = args.omp_wait_policy or os.environ.get("OMP_WAIT_POLICY", "(unset)")
    t = Table(title=f"plane sweep, objects scene seed {args.seed}, {args.sources} sources, {args.threads} threads "
                    f"on cores {cores}, OMP_WAIT_POLICY={policy}")
    def median_s(size, loaded, backend):
        v = [r["seconds"] for r in rows if (r["size"], r["loaded"], r["backend"]) == (size, loaded, backend)]
        return float(np.median(v)) if v else float("nan")

    for col in ("size", "MP", "backend", "busy process", "s / view", "× torch", "× idle", "CPU s", "start-up s",
                "peak MB", "load", "hypotheses per stage", "cov@0.5", "med err kept", "med err all", "<1 % all"):
        t.add_column(col, justify="right")
    for r in sorted(rows, key=lambda r: (args.sizes.index(r["size"]), r["loaded"], args.backends.index(r["backend"]))):
        w, h = (int(x) for x in r["size"].split("x"))
        up = upsample_for((w, h), args.upsample)
        vs_torch = median_s(r["size"], r["loaded"], "torch") / r["seconds"]  # nan without a torch run
        vs_idle = r["seconds"] / median_s(r["size"], False, r["backend"])
        t.add_row(r["size"] + (f" (1/{up})" if up > 1 else ""), f"{w * h / 1e6:.2f}", r["backend"],
                  "yes" if r["loaded"] else "", f"{r['seconds']:.2f}",
                  "" if math.isnan(vs_torch) else f"{vs_torch:.2f}",
                  f"{vs_idle:.2f}" if r["loaded"] else "", f"{r['cpu_seconds']:.2f}",
                  f"{r['startup_s']:.1f}", f"{r['peak_rss_mb']:.0f}", f"{r['load_at_start']:.1f}",
                  " / ".join(f"{s['scale']}x:{s['hypotheses']}" for s in r["stages"]),
                  f"{r['coverage_at_0.5']:.3f}", f"{100 * r['median_rel_err_kept']:.3f} %",
                  f"{100 * r['median_rel_err_all']:.3f} %", f"{r['within_1pct_all']:.3f}")
    Console(width=220).print(t)
    print("(1/N): rendered at 1/N of the size and enlarged; × torch: the median torch run's time over this one's "
          "(same size and load); × idle: this run's time over the median idle run's (same backend); "
          "load: 1-minute load average at the run's start")
    print(f"machine: {machine_line(args.threads)}")
    print(json.dumps(rows))


# ----------------------------------------------------------------------------- calibration


def profile(args) -> None:
    """Seconds per view of each step of the estimate (in process; see the module docstring)."""
    import collections
    import functools

    import torch
    from rich.console import Console
    from rich.table import Table

    import mvsrecon.depth.planesweep as ps
    import mvsrecon.depth.planesweep_kernels as kern

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    torch.set_num_threads(args.threads)
    kern.warm_up()
    spent: dict[str, float] = collections.defaultdict(float)

    def timed(fn, label):
        @functools.wraps(fn)
        def wrapper(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[label] += time.perf_counter() - t
        return wrapper

    for name in ("_grey", "_resize", "reference_windows", "tilted_plane_hypotheses", "_sweep_kernels",
                 "_sweep_torch", "_winners_kernels", "_winners_torch", "normals_from_depth"):
        setattr(ps, name, timed(getattr(ps, name), name))
    for name in ("_bands", "_usable_sources"):
        setattr(ps.PlaneSweepEstimator, name, staticmethod(timed(getattr(ps.PlaneSweepEstimator, name), name)))
    ps.PlaneSweepEstimator._finish = timed(ps.PlaneSweepEstimator._finish, "_finish")
    run_tasks = kern.run_tasks
    kern.run_tasks = lambda fn, tasks, threads: timed(run_tasks, f"  kernel {fn.__name__}")(fn, tasks, threads)
    console = Console()
    for size in args.sizes:
        w, h = (int(x) for x in size.split("x"))
        data, _, views = scene_case(Path(args.work), "objects", args.seed, args.views, (w, h), args.sources,
                                    upsample_for((w, h), args.upsample))
        ref = len(views) // 2
        srcs = [data[i] for i, _ in views[ref].sources]
        est = ps.PlaneSweepEstimator(backend=args.backend)
        est.estimate(data[ref], srcs, views[ref].depth_range)  # warm-up
        spent.clear()
        load = loadavg()
        totals = []
        for _ in range(args.repeat):
            t = time.perf_counter()
            res = est.estimate(data[ref], srcs, views[ref].depth_range)
            totals.append(time.perf_counter() - t)
        stages = ", ".join(f"{'x'.join(map(str, st['size']))} ({st['hypotheses']} hyp.) {st['time_s']:.2f} s"
                           for st in res.info["stages"])
        t = Table(title=f"plane sweep per operation, {size}, {args.backend}, {len(srcs)} sources, {args.threads} "
                        f"threads: {' / '.join(f'{x:.2f}' for x in totals)} s per view (load {load:.1f})",
                  caption=f"stages (last run): {stages}")
        t.add_column("operation")
        t.add_column("s / view", justify="right")
        t.add_column("share", justify="right")
        mean = sum(totals) / len(totals)
        for label, sec in sorted(spent.items(), key=lambda kv: -kv[1]):
            t.add_row(label, f"{sec / args.repeat:.3f}", f"{sec / args.repeat / mean:.0%}")
        console.print(t)
    print(f"machine: {machine_line(args.threads)}")


def _fit_logistic(X: np.ndarray, y: np.ndarray, w: np.ndarray, l2: float = 1e-3, iters: int = 50):
    """Weighted L2-regularised logistic regression by Newton's method -> (weights, bias)."""
    A = np.hstack([X, np.ones((len(X), 1))])
    beta = np.zeros(A.shape[1])
    reg = l2 * np.eye(A.shape[1])
    reg[-1, -1] = 0.0
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-(A @ beta)))
        g = A.T @ (w * (p - y)) + reg @ beta
        Hm = (A * (w * p * (1 - p))[:, None]).T @ A + reg
        step = np.linalg.solve(Hm, g)
        beta -= step
        if np.abs(step).max() < 1e-8:
            break
    return beta[:-1], beta[-1]


def calibrate(args) -> None:
    import torch

    from mvsrecon.depth import planesweep as ps

    torch.set_num_threads(args.threads)
    work = Path(args.work)
    est = ps.PlaneSweepEstimator()
    rng = np.random.default_rng(0)
    Xs, ys, ws = [], [], []
    cases = ([(k, s, (640, 480), (1, 4, 6)) for k in ("objects", "room", "facade") for s in (10, 11)]
             + [(k, 10, (320, 240), (1, 4, 6)) for k in ("objects", "room", "facade")])
    for kind, seed, size, refs in cases:
        data, gts, views = scene_case(work, kind, seed, 8, size, args.sources)
        for r in refs:
            res, feats = est.estimate_with_features(data[r], [data[i] for i, _ in views[r].sources],
                                                    views[r].depth_range)
            gt = gts[r]
            use = (gt > 0) & (res.depth > 0)
            rel = np.abs(res.depth - gt) / np.maximum(gt, 1e-12)
            idx = np.flatnonzero(use.ravel())
            idx = rng.choice(idx, size=min(len(idx), 30000), replace=False)
            Xs.append(feats.reshape(feats.shape[0], -1).numpy().T[idx])
            ys.append((rel.ravel()[idx] < 0.01).astype(np.float64))
            ws.append(np.full(len(idx), 1.0 / len(idx)))
            print(f"{kind} seed {seed} {size} view {r}: within 1 % {ys[-1].mean():.3f}", flush=True)
    X, y, w = np.vstack(Xs), np.concatenate(ys), np.concatenate(ws)
    weights, bias = _fit_logistic(X, y, w * len(ws))
    model = {"target": ps.CONFIDENCE_MODEL["target"], "weights": [round(float(v), 4) for v in weights],
             "bias": round(float(bias), 4),
             "fitted_on": f"bench/depth_planesweep.py --calibrate: objects/room/facade seeds 10-11 640x480 and "
                          f"seed 10 320x240, {args.sources} sources, {len(ws)} views"}
    print("CONFIDENCE_MODEL =", json.dumps(model, indent=4))

    print("\nreliability on the tests' scenes (objects, seeds 0 and 1, 320x240, 6 views, view 2):")
    bins = np.linspace(0, 1, 11)
    for seed in (0, 1):
        data, gts, views = scene_case(work, "objects", seed, 6, (320, 240), args.sources)
        res, feats = est.estimate_with_features(data[2], [data[i] for i, _ in views[2].sources], views[2].depth_range)
        conf = ps.calibrated_confidence(feats, model).numpy()
        gt = gts[2]
        ok = (gt > 0) & (res.depth > 0)
        rel = np.abs(res.depth - gt) / np.maximum(gt, 1e-12)
        line = []
        for lo, hi in zip(bins[:-1], bins[1:]):
            m = ok & (conf >= lo) & (conf < hi + (hi == 1))
            if m.sum() >= 50:
                line.append(f"[{lo:.1f},{hi:.1f}): {(rel[m] < 0.01).mean():.2f} (n={m.sum()})")
        print(f"  seed {seed}:", "; ".join(line))
        print("   ", accuracy(np.where(ok, res.depth, 0), np.where(ok, conf, 0), gt))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", default=["640x480", "1152x864", "3072x2048"])
    ap.add_argument("--backends", nargs="+", default=["torch", "kernels"], choices=["torch", "kernels"])
    ap.add_argument("--repeat", type=int, default=1, help="rounds of every configuration (they take turns)")
    ap.add_argument("--load", action="store_true", help="also run every configuration beside one busy process")
    ap.add_argument("--omp-wait-policy", default="PASSIVE",
                    help="OMP_WAIT_POLICY of the runs ('' keeps the environment's)")
    ap.add_argument("--sources", type=int, default=10)
    ap.add_argument("--views", type=int, default=11)
    ap.add_argument("--upsample", default="auto",
                    help="render at size/N and enlarge (time/memory at sizes too slow to render); "
                         "auto: the smallest power of two that renders at most 1 MP")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--backend", default="kernels", choices=["torch", "kernels"],
                    help="the backend of --profile (the table's children get theirs from --backends)")
    ap.add_argument("--cpus", default="", help=argparse.SUPPRESS)
    ap.add_argument("--planesweep", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="plane-sweep settings other than the defaults (values as JSON), e.g. refine_iterations=1")
    ap.add_argument("--work", default="/tmp/mvsrecon_bench")
    ap.add_argument("--calibrate", action="store_true")
    ap.add_argument("--profile", action="store_true", help="time each step of one estimate, in process")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    Path(args.work).mkdir(parents=True, exist_ok=True)
    if args.child:
        child(args)
    elif args.calibrate:
        calibrate(args)
    elif args.profile:
        profile(args)
    else:
        table(args)


if __name__ == "__main__":
    main()
