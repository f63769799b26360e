"""The depth stage's GPU path, tested on the CPU: the prefetch/estimate/write pipeline (same bytes as
the sequential loop, threads that stop), the per-view memory plan (policy chosen from a fake budget,
the same depth either way, a clear error past the largest size) and the planner's accuracy."""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
import torch

from mvsrecon.depth import memory
from mvsrecon.depth.base import DepthResult, ViewData
from mvsrecon.depth.mvsformer import MVSFormerEstimator, resolve_precision
from mvsrecon.depth.stage import DepthConfig, LocalExecutor, ViewOutcome, run_depth
from mvsrecon.errors import EstimationError, InputError
from mvsrecon.model import build_mvsformer
from mvsrecon.pipeline.infer import load_scene_for_depth
from mvsrecon.scene.prepare import PrepareConfig
from mvsrecon.synthetic import SyntheticConfig, run_synthetic

pytestmark = pytest.mark.usefixtures("one_thread")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("syn") / "scene"
    run_synthetic(SyntheticConfig(seed=4, views=4, width=80, height=64), out)
    return load_scene_for_depth(out, PrepareConfig(num_src=2))[0]


@pytest.fixture(scope="module")
def network():
    torch.manual_seed(0)
    return build_mvsformer("mvsformer-p")


class LazySources(Sequence):
    """The ranked sources of one reference as a sequence that loads each image on access (what
    the depth stage passed estimators before the pipeline)."""

    def __init__(self, cache, indices):
        self.cache, self.indices = cache, list(indices)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return LazySources(self.cache, self.indices[i])
        return self.cache.view_data(self.indices[i])


class SequentialExecutor:
    """The depth stage's loop before the pipeline: each view loaded lazily and estimated in the caller's thread."""

    def run(self, estimator, tasks, images):
        for task in tasks:
            t0 = time.perf_counter()
            try:
                result = estimator.estimate(images.view_data(task.index), LazySources(images, task.sources),
                                            task.depth_range)
            except EstimationError as e:
                yield ViewOutcome(task, error=e.message, seconds=time.perf_counter() - t0)
                continue
            yield ViewOutcome(task, result, seconds=time.perf_counter() - t0)


def _hashes(out: Path) -> dict[str, str]:
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(out.rglob("*")) if p.is_file() and p.suffix != ".json"}


def _our_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("mvsrecon-depth")]


def test_pipeline_writes_the_same_bytes_as_the_sequential_loop(scene, network, tmp_path):
    est = MVSFormerEstimator(network, "mvsformer-p")
    conf = DepthConfig(estimator="mvsformer-p", num_src=2)
    a = run_depth(conf, scene, tmp_path / "pipeline", estimator=est)
    b = run_depth(conf, scene, tmp_path / "sequential", estimator=est, executor=SequentialExecutor())
    assert a.complete and b.complete and sorted(a.computed) == sorted(b.computed) == [v.name for v in scene.views]
    ha, hb = _hashes(tmp_path / "pipeline"), _hashes(tmp_path / "sequential")
    assert any(k.startswith("depth/") for k in ha) and ha == hb
    record = json.loads(next((tmp_path / "pipeline" / "views").glob("*.json")).read_text())
    assert record["info"]["source_features"] == "recompute" and record["info"]["precision"] == "fp32"
    assert not _our_threads()


class Scripted:
    """A fake estimator: ``plan[view name]`` is "ok", "fail" (EstimationError), "raise" (RuntimeError)
    or "spin" (runs Python steps for a minute)."""

    name = "scripted"

    def __init__(self, plan: dict[str, str]):
        self.plan, self.started = plan, []

    def settings(self):
        return {}

    def estimate(self, ref: ViewData, sources, depth_range):
        self.started.append(ref.name)
        what = self.plan.get(ref.name, "ok")
        if what == "fail":
            raise EstimationError(f"cannot do {ref.name}")
        if what == "raise":
            raise RuntimeError(f"bug in {ref.name}")
        if what == "spin":
            deadline = time.time() + 60
            while time.time() < deadline:
                time.sleep(0.01)
        assert len(sources) == 2 and sources[0].image.shape == ref.image.shape
        return DepthResult(depth=np.full(ref.image.shape[:2], 1.5, np.float32),
                           confidence=np.ones(ref.image.shape[:2], np.float32), info={"what": what})


def test_an_estimation_error_fails_one_view_and_a_bug_stops_the_threads(scene, tmp_path):
    names = [v.name for v in scene.views]
    s = run_depth(DepthConfig(num_src=2), scene, tmp_path / "a", estimator=Scripted({names[1]: "fail"}))
    assert list(s.failed) == [names[1]] and sorted(s.computed) == sorted(set(names) - {names[1]})
    est = Scripted({names[2]: "raise"})
    t0 = time.time()
    with pytest.raises(RuntimeError, match="bug in"):
        run_depth(DepthConfig(num_src=2), scene, tmp_path / "b", estimator=est)
    assert time.time() - t0 < 20 and not _our_threads()
    assert est.started == names[:3]  # nothing ran after the bug
    assert len(list((tmp_path / "b" / "views").glob("*.json"))) == 2  # the views before it were written


def test_stopping_mid_view_interrupts_the_estimate(scene, tmp_path):
    from mvsrecon.depth.stage import ImageCache, ViewTask

    names = [v.name for v in scene.views]
    tasks = [ViewTask(k, v.name, [s for s, _ in v.sources[:2]], tuple(v.depth_range))
             for k, v in enumerate(scene.views)]
    outcomes = LocalExecutor().run(Scripted({names[1]: "spin"}), tasks, ImageCache(scene))
    assert next(outcomes).task.name == names[0]
    time.sleep(0.3)  # view 1 is spinning now
    t0 = time.time()
    outcomes.close()
    assert time.time() - t0 < 5 and not _our_threads()


def test_ctrl_c_while_waiting_stops_the_threads(scene, tmp_path):
    names = [v.name for v in scene.views]
    main = threading.main_thread().ident
    # Ctrl-C as an interactive process handles it. A pytest started in the background by a
    # non-interactive shell (`cmd &`, nohup) inherits SIGINT ignored (POSIX), and the signal was
    # lost: this test failed twice so. Python's handler for the test's run; say if it was another.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    if previous not in (signal.default_int_handler, signal.SIG_IGN):
        warnings.warn(f"SIGINT was handled by {previous!r} before this test", stacklevel=1)
    timer = threading.Timer(1.0, signal.pthread_kill, (main, signal.SIGINT))
    timer.start()
    t0 = time.time()
    try:
        with pytest.raises(KeyboardInterrupt):
            run_depth(DepthConfig(num_src=2), scene, tmp_path / "c", estimator=Scripted({names[1]: "spin"}))
    finally:
        timer.join()
        signal.signal(signal.SIGINT, previous)
    assert time.time() - t0 < 10 and not _our_threads()


# ----------------------------------------------------------------------------- the memory plan


def test_policy_follows_the_budget_and_gives_the_same_depth(scene, network, monkeypatch):
    from mvsrecon.depth.stage import ImageCache

    # at this toy size both predictions are about the fitted base; scale them up to what a few
    # sources cost at a real size, where caching needs more than streaming
    for policy, per_source in (("cache", 60.0), ("recompute", 5.0)):
        monkeypatch.setitem(memory.PEAK_MODELS, ("mvsformer-p", policy),
                            memory.PeakModel(5 * 2 ** 20, 20000.0, 1000 * per_source, 0.0, 0.0))
    view = scene.views[0]
    cache = ImageCache(scene)
    ref, sources = cache.view_data(0), [cache.view_data(s) for s, _ in view.sources[:2]]
    h, w = ref.image.shape[:2]
    need = {p: memory.predict_peak("mvsformer-p", h, w, 2, p) for p in ("cache", "recompute")}
    assert need["cache"] > need["recompute"]
    roomy = int(need["cache"] / memory.HEADROOM) + 1
    tight = int(need["recompute"] / memory.HEADROOM) + 1
    assert tight < need["cache"] / memory.HEADROOM
    results = {}
    for budget, policy in ((roomy, "cache"), (tight, "recompute")):
        est = MVSFormerEstimator(network, "mvsformer-p", memory_budget=budget)
        results[policy] = est.estimate(ref, sources, view.depth_range)
        assert results[policy].info["source_features"] == policy
    assert np.array_equal(results["cache"].depth, results["recompute"].depth)
    assert np.array_equal(results["cache"].confidence, results["recompute"].confidence)
    # without a budget the CPU streams, whatever its free memory
    assert MVSFormerEstimator(network, "mvsformer-p").estimate(ref, sources, view.depth_range).info[
        "source_features"] == "recompute"
    smallest = memory.predict_peak("mvsformer-p", 64, 64, 2)  # one padded block
    too_small = int((smallest + need["recompute"]) / 2 / memory.HEADROOM)
    with pytest.raises(EstimationError, match=r"largest size that fits is (\d+)x(\d+)") as err:
        MVSFormerEstimator(network, "mvsformer-p", memory_budget=too_small).estimate(ref, sources, view.depth_range)
    fw, fh = (int(x) for x in err.value.message.rsplit(" ", 1)[1].split("x"))
    assert fw < w and fh < h and "--max-size" in err.value.fix
    assert memory.predict_peak("mvsformer-p", fh, fw, 2) <= too_small * memory.HEADROOM


def test_an_out_of_memory_forward_falls_back_to_streaming_then_fails_the_view(scene, network, monkeypatch):
    from mvsrecon.depth.stage import ImageCache

    cache = ImageCache(scene)
    view = scene.views[0]
    ref, sources = cache.view_data(0), [cache.view_data(s) for s, _ in view.sources[:2]]
    est = MVSFormerEstimator(network, "mvsformer-p", memory_budget=1 << 40)
    real, calls = est._infer, []

    def infer(ref, sources, near, far, policy):
        calls.append(policy)
        if policy in fail:
            raise torch.OutOfMemoryError("fake")
        return real(ref, sources, near, far, policy)

    monkeypatch.setattr(est, "_infer", infer)
    fail = {"cache"}
    assert est.estimate(ref, sources, view.depth_range).info["source_features"] == "recompute"
    assert calls == ["cache", "recompute"]
    fail = {"cache", "recompute"}
    with pytest.raises(EstimationError, match="out of memory"):
        est.estimate(ref, sources, view.depth_range)


def test_precision_names():
    assert resolve_precision("auto", torch.device("cpu")) == "fp32"
    assert resolve_precision("auto", torch.device("cuda")) == "fp16"
    assert resolve_precision("FP16", torch.device("cpu")) == "fp16"
    with pytest.raises(InputError, match="precision"):
        resolve_precision("fp8", torch.device("cpu"))


_MEASURE = textwrap.dedent('''
    import json, sys, torch
    sys.path.insert(0, {bench!r})
    from model_forward import _scene
    from mvsrecon.model import build_mvsformer, make_proj
    torch.set_num_threads(2)  # as in the planner's fit
    variant, policy, S, sizes = {args!r}
    model = build_mvsformer(variant)

    def forward(h, w, n):
        K, poses = _scene(n, h, w)
        projs = [make_proj(K, T) for T in poses]
        img = torch.randn(1, 3, h, w)
        with torch.inference_mode():
            model.infer(img, projs[0], [(img.roll(7 * i, -1), projs[i + 1]) for i in range(n)], 1.0, 2.2,
                        source_features=policy)

    def status(key):
        for line in open("/proc/self/status"):
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024

    forward(64, 64, 1)  # library code and one-time buffers in place first
    peaks = []
    for h, w in sizes:
        open("/proc/self/clear_refs", "w").write("5")  # VmHWM := VmRSS
        before = status("VmRSS")
        forward(h, w, S)
        peaks.append(status("VmHWM") - before)
    print(json.dumps(peaks))
''')
NO_HEAP = {"MALLOC_MMAP_THRESHOLD_": "65536", "MALLOC_TRIM_THRESHOLD_": "0"}
"""glibc maps every block of 64 kB or more on its own and returns each freed one at once: what
the process holds is then what its tensors hold, the same from run to run."""


def _measured_peaks(variant: str, policy: str, num_src: int, sizes, env=None) -> list[int]:
    """Peak bytes of one forward per size above what its process held before it (VmHWM reset)."""
    if not Path("/proc/self/clear_refs").exists():
        pytest.skip("needs Linux's /proc/self/clear_refs to reset the peak")
    code = _MEASURE.format(bench=str(ROOT / "bench"), args=(variant, policy, num_src, list(sizes)))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                       env={**os.environ, "OMP_NUM_THREADS": "2", **(env or {})})
    return json.loads(p.stdout.strip().splitlines()[-1])


def _misses(variant, policy, num_src, sizes, measured, predict) -> list[str]:
    misses = []
    for (h, w), got in zip(sizes, measured):
        want = predict(variant, h, w, num_src, policy)
        print(f"{variant} {policy} {h}x{w} {num_src} sources: predicted {want / 2 ** 20:.0f} MB, "
              f"measured {got / 2 ** 20:.0f} MB ({100 * (want / got - 1):+.1f} %)")
        if abs(want / got - 1) > 0.15:
            misses.append(f"{h}x{w}: predicted {want / 2 ** 20:.0f} MB, measured {got / 2 ** 20:.0f} MB")
    return misses


@pytest.mark.parametrize("variant", ["mvsformer", "mvsformer-p"])
def test_planner_predicts_the_network_peak_within_15_percent(variant):
    """The allocator-independent part of the prediction (all of it on CUDA but the images), against
    a process whose allocator keeps nothing it freed: there the sizes can share one process."""
    sizes = [(256, 320), (320, 384), (384, 512)]
    measured = _measured_peaks(variant, "recompute", 2, sizes, env=NO_HEAP)
    misses = _misses(variant, "recompute", 2, sizes, measured, memory.network_peak)
    assert not misses, f"{variant}: " + "; ".join(misses)


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["mvsformer", "mvsformer-p"])
@pytest.mark.parametrize("policy", ["recompute", "cache"])
def test_planner_predicts_the_cpu_peak_within_15_percent(variant, policy):
    """The whole CPU prediction against fresh processes with glibc's usual heap (which keeps freed
    blocks, so each size runs alone; the median of three runs, as the heap's reuse varies)."""
    sizes = [(320, 384), (640, 768), (1024, 1280)]
    measured = [sorted(_measured_peaks(variant, policy, 6, [size])[0] for _ in range(3))[1] for size in sizes]
    misses = _misses(variant, policy, 6, sizes, measured, memory.predict_peak)
    assert not misses, f"{variant} {policy}: " + "; ".join(misses)
