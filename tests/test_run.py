"""`mvsrecon run` end to end as a user runs it: subprocesses on a rendered scene, scored against its GT."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mvsrecon.io.ply import read_ply
from mvsrecon.synthetic import SyntheticConfig, run_synthetic

ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def mvsrecon(*args, check=True):
    r = subprocess.run([sys.executable, "-m", "cli.main", *map(str, args)], capture_output=True, text=True, env=ENV)
    if check:
        assert r.returncode == 0, r.stderr[-3000:]
    return r


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("syn") / "scene"
    run_synthetic(SyntheticConfig(seed=4, views=8, width=320, height=240), out)
    return out


@pytest.fixture(scope="module")
def sample_like_scene(tmp_path_factory):
    """The bundled sample's setting (12 views around the objects, 480x360) with another seed."""
    out = tmp_path_factory.mktemp("syn12") / "scene"
    run_synthetic(SyntheticConfig(seed=4, views=12, width=480, height=360), out)
    return out


@pytest.mark.slow
def test_run_then_eval_reaches_the_f_score_bar(sample_like_scene, tmp_path):
    # 12 views: with 8 views at 320x240 (the fixture above) the plane-sweep default reaches
    # F = 0.66 only, recall-bound: a third of the surface is seen by fewer than three cameras
    scene = sample_like_scene
    out = tmp_path / "out"
    r = mvsrecon("run", scene / "images", out, "--threads", "2")
    assert "images registered" in r.stdout and "planesweep" in r.stdout
    assert (out / "fused.ply").is_file() and (out / "fused.ply.vis").is_file()
    mvsrecon("eval", "points", out / "fused.ply", scene / "gt", "--align", out, "--json", tmp_path / "m.json")
    m = json.loads((tmp_path / "m.json").read_text())
    print("F-score", m["fscore"], "precision", m["precision"], "recall", m["recall"])
    assert m["fscore"] >= 0.8
    # a second identical command does nothing new
    before = (out / "fused.ply").stat().st_mtime_ns
    mvsrecon("run", scene / "images", out, "--threads", "2")
    assert (out / "fused.ply").stat().st_mtime_ns == before
    # the same folder with another config is refused, naming the option
    r = mvsrecon("run", scene / "images", out, "--num-src", "5", check=False)
    assert r.returncode == 2 and "--num-src" in r.stderr and "--overwrite" in r.stderr


@pytest.mark.slow
def test_kill_9_in_the_depth_stage_then_resume_gives_the_same_cloud(scene, tmp_path):
    ref, killed = tmp_path / "ref", tmp_path / "killed"
    args = ["--num-src", "4", "--threads", "1"]
    mvsrecon("run", scene / "images", ref, *args)
    proc = subprocess.Popen([sys.executable, "-m", "cli.main", "run", str(scene / "images"), str(killed), *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
    deadline = time.time() + 600
    while time.time() < deadline and len(list((killed / "dense" / "views").glob("*.json"))) < 2:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (killed / "fused.ply").exists()
    mvsrecon("run", scene / "images", killed, *args)
    a, b = read_ply(ref / "fused.ply"), read_ply(killed / "fused.ply")
    assert np.array_equal(a["xyz"], b["xyz"]) and np.array_equal(a["rgb"], b["rgb"])


def test_bad_inputs_end_with_one_clear_message(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    r = mvsrecon("run", empty, tmp_path / "out", check=False)
    assert r.returncode == 2 and "error" in r.stderr and "Traceback" not in r.stderr
    r = mvsrecon("run", tmp_path / "missing", tmp_path / "out", check=False)
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_the_final_cloud_is_copied_only_when_it_changed(tmp_path):
    from mvsrecon.pipeline.run import publish_copy

    src, dst = tmp_path / "fusion.ply", tmp_path / "fused.ply"
    src.write_bytes(b"ply one")
    assert publish_copy(src, dst) and dst.read_bytes() == b"ply one"
    before = dst.stat().st_mtime_ns
    time.sleep(0.01)
    assert not publish_copy(src, dst) and dst.stat().st_mtime_ns == before  # identical: left alone
    src.write_bytes(b"ply two")
    assert publish_copy(src, dst) and dst.read_bytes() == b"ply two"
    assert not publish_copy(tmp_path / "missing.ply", dst) and dst.read_bytes() == b"ply two"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fused.ply", "fusion.ply"]  # no temp file left
