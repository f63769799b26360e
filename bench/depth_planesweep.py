"""Plane-sweep depth benchmark: time per view, peak memory and accuracy on rendered scenes.

Each configuration runs in its own subprocess (``torch`` limited to ``--threads``), so its peak
memory (VmHWM from /proc/self/status, which includes reading the scene) is its own. The scenes
are the synthetic generator's ``objects`` scenes (``--views`` views, cached under ``--work``),
prepared as the pipeline prepares them (depth ranges from the sparse points, MVSNet view
selection with ``--sources`` sources); the reference is the middle view. Accuracy is against
the exact GT depth: the coverage kept at ``conf >= 0.5`` (fraction of GT pixels), the median
relative error of those pixels, of all pixels, and the fraction of all pixels within 1 %.

    python bench/depth_planesweep.py [--sizes 640x480 1600x1200] [--sources 10] [--threads 2]
    python bench/depth_planesweep.py --calibrate     # refit the confidence model (see below)

``--calibrate`` renders ``objects``, ``room`` and ``facade`` scenes with seeds that the tests do
not use, runs the estimator, and fits the logistic model of
:func:`mvsrecon.depth.planesweep.calibrated_confidence` (label: relative error < 1 %) by Newton's
method; it prints the model (to paste into ``CONFIDENCE_MODEL``) and a reliability table on the
tests' scenes (seeds 0 and 1).
"""
from __future__ import annotations

import argparse
import json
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


def child(args) -> None:
    import torch

    from mvsrecon.depth.planesweep import PlaneSweepEstimator

    torch.set_num_threads(args.threads)
    w, h = (int(x) for x in args.child.split("x"))
    data, gts, views = scene_case(Path(args.work), "objects", args.seed, args.views, (w, h), args.sources,
                                  args.upsample)
    ref = len(views) // 2
    srcs = [data[i] for i, _ in views[ref].sources]
    est = PlaneSweepEstimator()
    t0, c0 = time.perf_counter(), time.process_time()
    res = est.estimate(data[ref], srcs, views[ref].depth_range)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    out = {"size": args.child, "sources": len(srcs), "seconds": seconds, "cpu_seconds": cpu,
           "peak_rss_mb": status_mb("VmHWM"), "stages": res.info["stages"],
           **accuracy(res.depth, res.confidence, gts[ref])}
    emit(out)


def table(args) -> None:
    from rich.console import Console
    from rich.table import Table

    rows = []
    for size in args.sizes:
        cmd = [__file__, "--child", size, "--work", args.work, "--threads", str(args.threads),
               "--sources", str(args.sources), "--views", str(args.views), "--seed", str(args.seed),
               "--upsample", str(args.upsample)]
        r = run_child(cmd, threads=args.threads)
        if "error" in r:
            print(r["stderr"], file=sys.stderr)
            raise SystemExit(f"child for {size} failed")
        rows.append(r)
    up = f", rendered at 1/{args.upsample} and enlarged" if args.upsample > 1 else ""
    t = Table(title=f"plane sweep, objects scene seed {args.seed}, {args.threads} threads{up}")
    for col in ("size", "MP", "sources", "s / view", "CPU s", "peak MB", "hypotheses per stage",
                "cov@0.5", "med err kept", "med err all", "<1 % all"):
        t.add_column(col, justify="right")
    for r in rows:
        w, h = (int(x) for x in r["size"].split("x"))
        t.add_row(r["size"], f"{w * h / 1e6:.2f}", str(r["sources"]), f"{r['seconds']:.1f}", f"{r['cpu_seconds']:.1f}",
                  f"{r['peak_rss_mb']:.0f}", " / ".join(f"{s['scale']}x:{s['hypotheses']}" for s in r["stages"]),
                  f"{r['coverage_at_0.5']:.3f}", f"{100 * r['median_rel_err_kept']:.3f} %",
                  f"{100 * r['median_rel_err_all']:.3f} %", f"{r['within_1pct_all']:.3f}")
    Console(width=200).print(t)
    print(f"machine: {machine_line(args.threads)}")
    print(json.dumps(rows))


# ----------------------------------------------------------------------------- calibration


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
    cases = [(k, s, (320, 240), refs) for k in ("objects", "room", "facade") for s in (10, 11)
             for refs in [(1, 4, 6)]] + [("objects", 12, (640, 480), (2, 5))]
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
             "fitted_on": f"bench/depth_planesweep.py --calibrate: objects/room/facade seeds 10-11 320x240 and "
                          f"objects seed 12 640x480, {args.sources} sources, {len(ws)} views"}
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
    ap.add_argument("--sizes", nargs="+", default=["640x480", "1600x1200"])
    ap.add_argument("--sources", type=int, default=10)
    ap.add_argument("--views", type=int, default=11)
    ap.add_argument("--upsample", type=int, default=1,
                    help="render at size/N and enlarge (memory/time at sizes too slow to render, e.g. 4000x3000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--work", default="/tmp/mvsrecon_bench")
    ap.add_argument("--calibrate", action="store_true")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    Path(args.work).mkdir(parents=True, exist_ok=True)
    if args.child:
        child(args)
    elif args.calibrate:
        calibrate(args)
    else:
        table(args)


if __name__ == "__main__":
    main()
