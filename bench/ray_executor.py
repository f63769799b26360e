"""Depth stage on Ray: the local executor against Ray with 1 and 2 local workers, and Ray's cost per view.

One rendered ``objects`` scene (``--views`` views, prepared as ``mvsrecon infer`` prepares it) is
run through ``run_depth`` with the plane sweep: locally (one torch thread), then on a Ray instance
started in the child process with 1 and 2 CPUs (one worker of 1 thread per CPU). Each row runs in
its own subprocess. "first view" is the time from the stage's start to its first finished view
(worker start, estimator build, compiled-kernel load, one view); "s/view" is the steady rate
after it, (last - first) / (views - 1). Ray's overhead per view comes from a run with a trivial
estimator (a constant depth map, no work) through the same executor: its s/view, minus the local
executor's with the same estimator, is what shipping a view's images and returning its maps costs.
The Ray instance is started inside each child (``ray.init(num_cpus=N)``), so its start is the
"ray.init" column, not part of the stage.

    python bench/ray_executor.py                       # 24 views, 640x480, 4 sources
    python bench/ray_executor.py --views 12 --size 320x240 --json ray.json
"""
from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, machine_line, run_child  # noqa: E402

from mvsrecon.depth.ray_executor import EstimatorSpec  # noqa: E402


class ConstantDepth:
    """A trivial estimator: the middle of the depth range everywhere, confidence 1, no work."""

    name = "constant"

    def settings(self) -> dict:
        return {"estimator": self.name}

    def estimate(self, ref, sources, depth_range):
        import numpy as np

        from mvsrecon.depth.base import DepthResult

        depth = np.full((ref.height, ref.width), sum(depth_range) / 2, np.float32)
        return DepthResult(depth=depth, confidence=np.ones_like(depth),
                           normal=np.zeros((ref.height, ref.width, 3), np.float32))


@dataclass(frozen=True)
class ConstantSpec(EstimatorSpec):
    def build(self) -> ConstantDepth:
        return ConstantDepth()


def child(args) -> None:
    import torch

    from mvsrecon.depth.planesweep import PlaneSweepEstimator
    from mvsrecon.depth.ray_executor import RayExecutor
    from mvsrecon.depth.stage import DepthConfig, run_depth
    from mvsrecon.scene.importer import import_workspace
    from mvsrecon.scene.prepare import PrepareConfig, prepare_scene

    torch.set_num_threads(1)
    scene = import_workspace(args.scene)
    prepare_scene(scene, PrepareConfig(num_src=args.sources))
    trivial = args.estimator == "constant"
    estimator = ConstantDepth() if trivial else PlaneSweepEstimator()
    executor, init_s = None, 0.0
    if args.workers:
        import ray

        t0 = time.perf_counter()
        ray.init(num_cpus=args.workers, include_dashboard=False, log_to_driver=False, logging_level="WARNING",
                 object_store_memory=500 << 20)
        init_s = time.perf_counter() - t0
        spec = (ConstantSpec if trivial else EstimatorSpec)(estimator.name, device="cpu", threads=1)
        executor = RayExecutor(spec)
    times: list[float] = []
    t0 = time.perf_counter()

    def progress(ev) -> None:
        if ev.kind == "item" and ev.status == "done":
            times.append(time.perf_counter() - t0)

    summary = run_depth(DepthConfig(estimator=estimator.name, num_src=args.sources), scene, args.out,
                        estimator=estimator, overwrite=True, executor=executor, progress=progress)
    seconds = time.perf_counter() - t0
    assert summary.complete and len(times) == len(scene.views), summary.failed
    emit({"seconds": seconds, "first": times[0], "per_view": (times[-1] - times[0]) / (len(times) - 1),
          "init": init_s, "workers": len(summary.workers)})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--sources", type=int, default=4)
    ap.add_argument("--json", help="also write the rows here")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--scene", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    ap.add_argument("--estimator", default="planesweep", help=argparse.SUPPRESS)
    ap.add_argument("--workers", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args)

    from mvsrecon.synthetic import SyntheticConfig, run_synthetic

    w, h = (int(v) for v in args.size.split("x"))
    tmp = Path(tempfile.mkdtemp(prefix="bench_ray"))
    scene = tmp / "scene"
    run_synthetic(SyntheticConfig(seed=0, views=args.views, width=w, height=h), scene)
    env = {"RAY_AUTH_TOKEN": secrets.token_hex(16),  # else Ray writes a token into ~/.ray
           "RAY_USAGE_STATS_ENABLED": "0"}
    rows = []
    for estimator, workers in (("planesweep", 0), ("planesweep", 1), ("planesweep", 2),
                               ("constant", 0), ("constant", 1)):
        r = run_child([__file__, "--child", "--scene", str(scene), "--out", str(tmp / f"{estimator}{workers}"),
                       "--estimator", estimator, "--workers", str(workers), "--sources", str(args.sources)],
                      threads=1, env=env)
        r.update(estimator=estimator, executor=f"ray, {workers} worker(s)" if workers else "local")
        rows.append(r)
        print(json.dumps(r), file=sys.stderr, flush=True)
    local = {r["estimator"]: r for r in rows if r["executor"] == "local" and "error" not in r}
    print(f"\nDepth stage, {args.views} views of {w}x{h}, {args.sources} sources, 1 thread per worker\n")
    print("| estimator | executor | ray.init s | stage s | first view s | s/view after | × local (stage) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['estimator']} | {r['executor']} | error: {r['error']} |||||")
            continue
        base = local.get(r["estimator"])
        speed = f"{base['seconds'] / r['seconds']:.2f}" if base else ""
        init = f"{r['init']:.1f}" if r["init"] else ""
        print(f"| {r['estimator']} | {r['executor']} | {init} | {r['seconds']:.1f} | {r['first']:.2f} | "
              f"{r['per_view']:.3f} | {speed} |")
    ray1 = next((r for r in rows if r["estimator"] == "constant" and r["executor"] != "local" and "error" not in r),
                None)
    if ray1 and "constant" in local:
        print(f"\nRay's overhead per view (trivial estimator, 1 worker, s/view minus local's): "
              f"{1000 * (ray1['per_view'] - local['constant']['per_view']):.1f} ms")
    print(f"\n{machine_line(threads=1)}; load average now {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
