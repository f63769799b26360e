"""The depth stage on a real multi-process Ray cluster on this machine (a head and a separately
started worker node, one CPU each): outputs byte-equal to a local run's, with and without a worker
SIGKILLed mid-view; and the errors of a missing Ray or a wrong option.

The cluster is :func:`ray_cluster.loopback_cluster`'s. Plane sweep on the CPU with one thread is
deterministic, so the maps compare byte for byte.
"""
from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mvsrecon.depth.config import DepthConfig
from mvsrecon.errors import DependencyError, InputError
from mvsrecon.pipeline.infer import infer_workspace, make_executor
from mvsrecon.pipeline.options import InferOptions
from mvsrecon.scene.prepare import PrepareConfig
from mvsrecon.stage import read_marker
from mvsrecon.synthetic import SyntheticConfig, run_synthetic
from ray_cluster import loopback_cluster, worker_processes

needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed")

NUM_SRC = 3
MAPS = ("depth", "confidence", "normal", "stereo/depth_maps", "stereo/normal_maps")


def mvsrecon(*args, env):
    r = subprocess.run([sys.executable, "-m", "cli.main", *map(str, args)], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r


def infer_args(scene_dir, out):
    return ["infer", scene_dir, "--out", out, "--estimator", "planesweep", "--num-src", NUM_SRC, "--threads", 1]


def assert_same_maps(a: Path, b: Path) -> None:
    for sub in MAPS:
        names = sorted(p.name for p in (a / sub).iterdir())
        assert names and names == sorted(p.name for p in (b / sub).iterdir()), sub
        for name in names:
            assert (a / sub / name).read_bytes() == (b / sub / name).read_bytes(), f"{sub}/{name}"


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("syn") / "scene"
    run_synthetic(SyntheticConfig(seed=2, views=6, width=160, height=120), out)
    return out


@pytest.fixture(scope="module")
def cluster():
    """The loopback two-node cluster of :func:`ray_cluster.loopback_cluster`."""
    with loopback_cluster() as found:
        yield found


@pytest.fixture(scope="module")
def local_run(scene_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "ws"
    mvsrecon(*infer_args(scene_dir, out), env={**os.environ, "PYTHONUNBUFFERED": "1"})
    return out


@needs_ray
def test_ray_cluster_run_equals_a_local_run(scene_dir, local_run, cluster, tmp_path):
    address, env, _ = cluster
    out = tmp_path / "elsewhere" / "ws"  # a folder no node is told about: only the driver writes it
    r = mvsrecon(*infer_args(scene_dir, out), "--executor", "ray", "--ray-address", address, env=env)
    assert_same_maps(local_run, out)
    summary = read_marker(out)["summary"]
    assert summary["complete"] and len(summary["computed"]) == 6
    assert len(summary["workers"]) == 2  # one actor per node, each 1 CPU
    assert sum(w["views"] for w in summary["workers"].values()) == 6
    assert "workers" in r.stdout and all(w in r.stdout for w in summary["workers"])


@needs_ray
def test_a_worker_killed_mid_view_costs_nothing(scene_dir, local_run, cluster, tmp_path):
    address, _, _ = cluster
    killed, events = [], []

    def progress(ev):
        events.append(ev)
        if ev.stage == "depth" and ev.kind == "item" and ev.status == "done" and not killed:
            # that worker got two views at once: it is running its second now
            pid = int(ev.info["worker"].rsplit(":", 1)[1])
            os.kill(pid, signal.SIGKILL)
            killed.append(ev.info["worker"])

    out = tmp_path / "ws"
    summary = infer_workspace(DepthConfig(estimator="planesweep", num_src=NUM_SRC), scene_dir, out,
                              prepare=PrepareConfig(num_src=NUM_SRC), progress=progress,
                              options=InferOptions(threads=1, executor="ray", ray_address=address)).depth
    assert killed and summary.complete and not summary.failed
    # the views the killed worker held (the one it ran, and one sent before its death was seen)
    # were done again elsewhere
    retried = [ev.name for ev in events if ev.kind == "item" and ev.info.get("retries")]
    assert 1 <= len(retried) <= 2 and all(ev.info["worker"] != killed[0] for ev in events
                                           if ev.kind == "item" and ev.name in retried)
    assert summary.workers[killed[0]]["views"] == 1 and len(summary.workers) >= 2
    assert_same_maps(local_run, out)


def depth_workers(groups: list[int]) -> list[int]:
    """PIDs of the depth-worker actors (processes titled ``ray::Worker``) of the cluster's nodes."""
    return worker_processes(groups, b"ray::Worker")


@needs_ray
def test_ctrl_c_stops_the_workers_and_a_rerun_resumes(scene_dir, local_run, cluster, tmp_path):
    address, env, groups = cluster
    out = tmp_path / "ws"
    cmd = [sys.executable, "-m", "cli.main", *map(str, infer_args(scene_dir, out)), "--executor", "ray",
           "--ray-address", address]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline and not list((out / "views").glob("*.json")) and proc.poll() is None:
        time.sleep(0.05)
    assert depth_workers(groups)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(60) != 0, proc.stderr.read()[-3000:]
    done = len(list((out / "views").glob("*.json")))
    assert read_marker(out) is None and 1 <= done < 6  # stopped mid-stage
    deadline = time.time() + 30
    while depth_workers(groups):
        assert time.time() < deadline, "the workers outlived the driver's Ctrl-C"
        time.sleep(0.2)
    mvsrecon(*infer_args(scene_dir, out), "--executor", "ray", "--ray-address", address, env=env)
    summary = read_marker(out)["summary"]
    assert len(summary["reused"]) >= done and len(summary["computed"]) == 6 - len(summary["reused"])
    assert_same_maps(local_run, out)


def test_ray_executor_without_ray_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(DependencyError, match=r"pip install 'mvsrecon\[ray\]'"):
        make_executor(InferOptions(executor="ray"), "planesweep")


def test_executor_options_are_checked():
    with pytest.raises(InputError, match="--executor local or --executor ray"):
        make_executor(InferOptions(executor="dask"), "planesweep")
    with pytest.raises(InputError, match="--ray-address is for --executor ray"):
        make_executor(InferOptions(ray_address="10.0.0.1:6379"), "planesweep")
    assert make_executor(InferOptions(), "planesweep") is None
