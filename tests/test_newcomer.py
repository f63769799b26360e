"""What a newcomer's first hour found (issue 26): bounded flags, checks before SfM, messages that say
what happened. The option walk is in test_option_walk.py, the stop of the depth stage in
test_depth_stop.py, the out-of-memory child in test_signals.py, the unsafe checkpoint in test_weights.py."""
from __future__ import annotations

import importlib.util
import json
import os
import socket
import time
from pathlib import Path

import pytest

import cli.main  # noqa: F401 - registers the commands
from cli.app import main
from fusion_scene import make_workspace
from mvsrecon.depth.config import DepthConfig
from mvsrecon.depth.workspace import depth_path, record_path
from mvsrecon.errors import InputError
from mvsrecon.fusion import run_fusion
from mvsrecon.fusion.config import FusionConfig
from mvsrecon.pipeline.options import InferOptions
from mvsrecon.scene.io import save_scene_json
from mvsrecon.utils import limits

pytestmark = pytest.mark.usefixtures("one_thread")


def call(capsys, *args) -> tuple[int, str, str]:
    """(exit code, stdout, stderr with whitespace collapsed) of the CLI in this process."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return e.value.code, " ".join(out.split()), " ".join(err.split())


def call_ok(capsys, *args) -> tuple[str, str]:
    capsys.readouterr()
    main([str(a) for a in args])
    out, err = capsys.readouterr()
    return " ".join(out.split()), " ".join(err.split())


@pytest.fixture(scope="module")
def photos(tmp_path_factory) -> Path:
    from PIL import Image

    folder = tmp_path_factory.mktemp("photos") / "images"
    folder.mkdir()
    for i in range(3):
        Image.new("RGB", (160, 120), (40 * i, 0, 0)).save(folder / f"{i}.png")
    return folder


@pytest.fixture
def plane_ws(tmp_path) -> Path:
    """A 5-view analytic depth workspace (each view ranks 4 sources)."""
    ws = tmp_path / "ws"
    scene, _ = make_workspace(ws, n=5, noise=5e-4, seed=4)
    save_scene_json(scene, ws / "scene.json")
    return ws


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from mvsrecon.synthetic import SyntheticConfig, run_synthetic

    out = tmp_path_factory.mktemp("syn") / "scene"
    run_synthetic(SyntheticConfig(seed=2, views=4, width=96, height=72), out)
    return out


# ----------------------------------------------------------------------------- item 1: threads


def test_threads_are_bounded_by_the_cpus_this_process_may_use(photos, tmp_path, capsys, monkeypatch):
    cpus = limits.available_cpus()
    assert 1 <= cpus <= os.cpu_count()
    for command in (["run", photos, tmp_path / "o"], ["sfm", photos, tmp_path / "o"], ["infer", photos],
                    ["fuse", photos], ["train", "--out", tmp_path / "o"]):
        code, _, err = call(capsys, *command, "--threads", 999_999_999)
        assert code == 2 and f"--threads must be in 1 .. {cpus} (this machine has {cpus} CPU" in err, (command, err)
    assert not (tmp_path / "o").exists()
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})  # e.g. taskset -c 0
    assert limits.available_cpus() == 1
    with pytest.raises(InputError, match=r"--threads must be in 1 .. 1 \(this machine has 1 CPU\), got 2"):
        InferOptions(threads=2).validate()
    InferOptions(threads=2, executor="ray").validate()  # a Ray worker's CPUs are another machine's


# ----------------------------------------------------------------------------- item 2: --min-views


def test_min_views_above_the_sources_is_refused_or_warned_about(plane_ws, tmp_path, capsys):
    with pytest.raises(InputError, match=r"--min-views must be in 1 .. 10, got 1000000"):
        FusionConfig(min_views=1_000_000).validate()  # used to crash the kernel (SIGSEGV)
    code, _, err = call(capsys, "fuse", plane_ws, "--min-views", 5, "--out", tmp_path / "a.ply")
    assert code == 2 and "--min-views 5: no view of this workspace ranks more than 4 source views" in err, err
    assert not (tmp_path / "a.ply").exists()
    # the library (and `run`, whose workspace does not exist before it starts) fuses and says why it is empty
    s = run_fusion(FusionConfig(min_views=5), plane_ws, tmp_path / "b.ply", device="cpu")
    assert s.points == 0
    assert any(w.startswith("--min-views 5: no view has more than 4 source views") for w in s.warnings), s.warnings
    s = run_fusion(FusionConfig(depth_base=1e9), plane_ws, tmp_path / "c.ply", device="cpu")  # no depth agrees
    assert s.points == 0 and any(w.startswith("the cloud is empty: no pixel of the 5 views passed") for w in s.warnings)


# ----------------------------------------------------------------------------- item 4: before SfM


def test_run_checks_ray_and_min_points_before_sfm(photos, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for args, said in ((["--executor", "ray", "--ray-address", f"127.0.0.1:{port}"], "nothing answers at the Ray address"),
                       (["--executor", "ray", "--ray-address", "not-an-address"], "--ray-address must be HOST:PORT"),
                       (["--min-points", 9000], "--min-points 9000 is more than the --max-num-features 8192")):
        t0 = time.perf_counter()
        code, _, err = call(capsys, "run", photos, out, *args)
        assert code == 2 and said in err and "unexpected error" not in err, (args, err)
        assert time.perf_counter() - t0 < 2 and not out.exists()
    code, _, err = call(capsys, "infer", photos, "--executor", "ray", "--ray-address", "not-an-address")
    assert code == 2 and "--ray-address must be HOST:PORT" in err  # was a ValueError from ray.init (exit 1)
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a))
    code, _, err = call(capsys, "run", photos, out, "--executor", "ray")
    assert code == 2 and "--executor ray needs Ray, which is not installed" in err and not out.exists()


# ----------------------------------------------------------------------------- items 8, 9: messages


def test_a_rerun_says_what_it_reused_and_num_src_notes_only_when_asked(scene, tmp_path, capsys):
    ws = tmp_path / "ws"
    args = ["infer", scene, "--out", ws, "--estimator", "planesweep", "--threads", 1, "--device", "cpu"]
    out, err = call_ok(capsys, *args)
    assert "--num-src" not in out + err  # 3 sources of 4 views: the default's cap is nobody's choice
    out, err = call_ok(capsys, *args)
    assert "depth: reused (done before with the same options)" in out + err
    out, err = call_ok(capsys, *args, "--num-src", 10)
    assert "--num-src 10: no view ranks more than 3 source views" in out + err
    call_ok(capsys, "fuse", ws, "--device", "cpu")
    out, err = call_ok(capsys, "fuse", ws, "--device", "cpu")
    assert "fusion: reused" in out + err and "--num-src" not in out + err


def test_a_deleted_depth_map_is_named_with_the_command_that_recomputes_it(plane_ws, tmp_path, capsys):
    from mvsrecon.depth.workspace import load

    names = [v.name for v in load(plane_ws).views]
    for name in names:  # what the depth stage writes last for each view
        record_path(plane_ws, name).parent.mkdir(exist_ok=True)
        record_path(plane_ws, name).write_text(json.dumps({"view": name}))
    depth_path(plane_ws, names[2]).unlink()
    out, _ = call_ok(capsys, "fuse", plane_ws, "--out", tmp_path / "c.ply", "--device", "cpu")
    assert (f"warning: 1 view(s) lost their depth map since the depth stage made it and were left out: {names[2]}; "
            f"`mvsrecon infer {plane_ws}`") in out, out


def test_registered_counts_the_photos_given():
    from mvsrecon.sfm.stage import SfMSummary

    s = SfMSummary(images=7, registered=7, skipped=[{"name": "8.jpg", "reason": "cannot decode image"},
                                                    {"name": "notes.txt", "reason": "not an image file"}])
    assert s.registered_text() == "7 / 8 (1 skipped, see the warnings)"
    assert SfMSummary(images=7, registered=6).registered_text() == "6 / 7"


def test_alpha_channels_are_named_and_tiny_photos_are_too_small(tmp_path):
    from PIL import Image

    from mvsrecon.sfm.intake import collect_images, intake_warnings

    folder = tmp_path / "photos"
    folder.mkdir()
    for i, mode in enumerate(("RGBA", "RGB", "LA")):
        Image.new(mode, (160, 120), (i * 50,) * len(mode)).save(folder / f"{i}.png")
    found = collect_images(folder, tmp_path)
    assert found.alpha == ["0.png", "2.png"]
    assert any(w.startswith("2 photo(s) have an alpha channel, which is ignored") and "0.png, 2.png" in w
               for w in intake_warnings(found, tmp_path))
    tiny = tmp_path / "tiny"
    tiny.mkdir()
    for i in range(3):
        Image.new("RGB", (32, 32), (i * 50, 0, 0)).save(tiny / f"{i}.png")
    with pytest.raises(InputError, match=r"too small for structure from motion \(the largest is 32x32 px\)") as e:
        collect_images(tiny, tmp_path)
    assert "128 px" in e.value.fix and "overlap" not in e.value.fix


def test_depth_config_accepts_its_documented_range():
    DepthConfig(num_src=limits.MAX_SOURCES, max_size=64).validate()
    with pytest.raises(InputError, match="--num-src must be in 1 .. 1000"):
        DepthConfig(num_src=limits.MAX_SOURCES + 1).validate()
