"""Every option checked before any work: a bad one fails at once with exit 2, names its flag and
writes nothing; caps are said once."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from mvsrecon.depth.config import ESTIMATORS, DepthConfig
from mvsrecon.errors import InputError
from mvsrecon.fusion.config import FusionConfig
from mvsrecon.pipeline.options import InferOptions
from mvsrecon.scene.prepare import PrepareConfig
from mvsrecon.sfm.config import SfMConfig

ENV = {**os.environ, "COLUMNS": "500"}  # rich wraps error lines at the terminal width


@pytest.fixture(scope="module")
def photos(tmp_path_factory) -> Path:
    from PIL import Image

    folder = tmp_path_factory.mktemp("photos") / "images"
    folder.mkdir()
    for i in range(3):
        Image.new("RGB", (64, 48), (40 * i, 0, 0)).save(folder / f"{i}.png")
    return folder


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from mvsrecon.synthetic import SyntheticConfig, run_synthetic

    out = tmp_path_factory.mktemp("syn") / "scene"
    run_synthetic(SyntheticConfig(seed=2, views=4, width=96, height=72), out)
    return out


@pytest.fixture(scope="module")
def depth_run(scene, tmp_path_factory):
    """A depth workspace made with --num-src above what the 4 views rank, and its events."""
    from mvsrecon.pipeline.infer import infer_workspace

    ws, events = tmp_path_factory.mktemp("ws") / "ws", []
    infer_workspace(DepthConfig(estimator="planesweep", num_src=30), scene, ws,
                    options=InferOptions(device="cpu", threads=1), progress=events.append)
    return ws, events


def snapshot(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in sorted(folder.rglob("*"))}


def in_process(capsys, *args) -> tuple[int, str, float]:
    """(exit code, stderr with whitespace collapsed, seconds) of the CLI's ``main`` in this process,
    with the stages' modules already imported, so the time is the command's own."""
    import cli.main  # noqa: F401 - registers the commands
    import mvsrecon.pipeline.infer  # noqa: F401
    import mvsrecon.pipeline.run  # noqa: F401
    from cli.app import main
    from mvsrecon.utils.lazy import import_pycolmap

    import_pycolmap()
    capsys.readouterr()
    t0 = time.perf_counter()
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    seconds = time.perf_counter() - t0
    return e.value.code, " ".join(capsys.readouterr().err.split()), seconds


no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")


@pytest.mark.parametrize("args, flag", [
    (["--conf", "2"], "--conf"),
    (["--shard", "3/2"], "--shard"),
    (["--shard", "half"], "--shard"),
    (["--max-size", "0"], "--max-size"),
    (["--num-src", "0"], "--num-src"),
    (["--threads", "0"], "--threads"),
    (["--estimator", "bogus"], "--estimator"),
    (["--device", "gpu"], "--device"),
    pytest.param(["--device", "cuda"], "--device", marks=no_cuda),
    (["--weights", "missing.pth"], "--weights"),
    (["--matcher", "bagofwords"], "--matcher"),
    (["--num-neighbors", "0"], "--num-neighbors"),
    (["--vocab-tree", "missing.bin"], "--vocab-tree"),
    (["--until", "mesh"], "--until"),
    (["--executor", "dask"], "--executor"),
    (["--ray-address", "10.0.0.1:6379"], "--ray-address"),
])
def test_run_with_a_bad_option_fails_at_once_and_writes_nothing(photos, tmp_path, capsys, args, flag):
    out = tmp_path / "out"
    code, err, seconds = in_process(capsys, "run", photos, out, *args)
    assert code == 2 and flag in err and "unexpected error" not in err, err
    assert seconds < 1.0, seconds
    assert not out.exists()


def test_the_console_command_exits_2_too(photos, tmp_path):
    out = tmp_path / "out"
    for args, said in ((["--conf", "2"], "--conf must be in [0, 1]"),
                       *([(["--device", "cuda"], "--device cuda")] if not torch.cuda.is_available() else [])):
        r = subprocess.run([sys.executable, "-m", "cli.main", "run", str(photos), str(out), *args],
                           capture_output=True, text=True, env=ENV)
        assert r.returncode == 2 and said in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert not out.exists()


def test_the_checks_run_before_torch_is_loaded(photos, tmp_path):
    """The command line checks every option before it imports the stages, so a bad option does
    not wait for torch to load (seconds on a busy machine)."""
    code = ("import sys\n"
            "from mvsrecon.errors import InputError\n"
            "from mvsrecon.fusion.config import FusionConfig\n"
            "from mvsrecon.pipeline.checks import check_run\n"
            "from mvsrecon.pipeline.options import InferOptions, RunConfig\n"
            "try:\n"
            "    check_run(RunConfig(fusion=FusionConfig(conf=2)), sys.argv[1], sys.argv[2], 'fuse', InferOptions())\n"
            "except InputError as e:\n"
            "    print(e.message)\n"
            "print('torch' in sys.modules)\n")
    r = subprocess.run([sys.executable, "-c", code, str(photos), str(tmp_path / "out")], capture_output=True,
                       text=True, env=ENV)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == ["--conf must be in [0, 1], got 2", "False"], r.stdout


def test_infer_and_fuse_with_a_bad_option_fail_at_once_and_change_nothing(scene, depth_run, tmp_path, capsys):
    ws, _ = depth_run
    before_scene, before_ws = snapshot(scene), snapshot(ws)
    for args, flag in ((["infer", scene, "--estimator", "bogus"], "--estimator"),
                       (["infer", scene, "--shard", "3/2"], "--shard"),
                       (["infer", scene, "--num-src", "0"], "--num-src"),
                       (["infer", scene, "--out", tmp_path / "new", "--precision", "fp8"], "--precision"),
                       (["fuse", ws, "--conf", "2"], "--conf"),
                       (["fuse", ws, "--num-src", "0"], "--num-src"),
                       (["fuse", ws, "--pix-base", "0"], "--pix-base"),
                       (["fuse", ws, "--threads", "0"], "--threads"),
                       (["prepare", scene, tmp_path / "new", "--num-src", "0"], "--num-src"),
                       (["sfm", scene / "images", tmp_path / "new", "--max-image-size", "10"], "--max-image-size")):
        code, err, seconds = in_process(capsys, *args)
        assert code == 2 and flag in err and "unexpected error" not in err, (args, err)
        assert "num_src" not in err and "max_image_size" not in err, err
        assert seconds < 1.0, (args, seconds)
    assert snapshot(scene) == before_scene and snapshot(ws) == before_ws
    assert not (tmp_path / "new").exists()


def test_an_output_path_that_is_a_file_exits_2(photos, scene, depth_run, tmp_path, capsys):
    ws, _ = depth_run
    afile = tmp_path / "afile"
    afile.write_text("mine")
    for args, said in ((["run", photos, afile], "the output folder is a file"),
                       (["run", photos, afile / "sub"], "would lie inside a file"),
                       (["sfm", photos, afile], "the output folder is a file"),
                       (["infer", scene, "--out", afile], "--out is a file"),
                       (["prepare", scene, afile], "the output folder is a file"),
                       (["fuse", ws, "--out", tmp_path], "--out is a folder"),
                       (["fuse", ws, "--out", tmp_path / "cloud.txt"], "--out must name a .ply file")):
        code, err, _ = in_process(capsys, *args)
        assert code == 2 and said in err and "unexpected error" not in err, (args, err)
    assert afile.read_text() == "mine" and sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_a_num_src_above_the_views_is_said_once(depth_run):
    _, events = depth_run
    messages = [e for e in events if e.kind == "message"]
    assert [(e.stage, e.status) for e in messages] == [("depth", "warning")]
    assert messages[0].name.startswith("--num-src 30: no view ranks more than 3 source views")


def test_a_num_src_the_views_have_is_not_warned_about(scene):
    from mvsrecon.pipeline.infer import load_scene_for_depth, num_src_cap

    loaded, _ = load_scene_for_depth(scene, PrepareConfig(num_src=3))
    assert num_src_cap(3, loaded) is None and "--num-src 4" in num_src_cap(4, loaded)


@pytest.mark.parametrize("conf, flag", [
    (SfMConfig(camera_model="FISHEYE9"), "--camera-model"), (SfMConfig(camera_params="1"), "--camera-params"),
    (SfMConfig(matcher="x"), "--matcher"), (SfMConfig(mapper="x"), "--mapper"),
    (SfMConfig(num_neighbors=0), "--num-neighbors"), (SfMConfig(num_neighbors=1001), "--num-neighbors"),
    (SfMConfig(vocab_tree="/nonexistent/tree.bin"), "--vocab-tree"),
    (SfMConfig(max_num_features=0), "--max-num-features"), (SfMConfig(sequential_overlap=0), "--sequential-overlap"),
    (SfMConfig(max_image_size=10), "--max-image-size"),
    (SfMConfig(undistort_max_image_size=10), "--undistort-max-image-size"), (SfMConfig(threads=0), "--threads"),
    (PrepareConfig(num_src=0), "--num-src"), (PrepareConfig(depth_percentiles=(99.0, 1.0)), "--depth-percentiles"),
    (PrepareConfig(depth_margin=-1), "--depth-margin"), (PrepareConfig(theta0=-1), "--theta0"),
    (PrepareConfig(sigma1=0), "--sigma1"), (PrepareConfig(sigma2=0), "--sigma2"),
    (PrepareConfig(min_points=0), "--min-points"), (PrepareConfig(depth_num=1), "--depth-num"),
    (DepthConfig(estimator="x"), "--estimator"), (DepthConfig(num_src=0), "--num-src"),
    (DepthConfig(max_size=0), "--max-size"),
    (FusionConfig(method="x"), "--method"), (FusionConfig(conf=2), "--conf"), (FusionConfig(num_src=0), "--num-src"),
    (FusionConfig(pix_base=0), "--pix-base"), (FusionConfig(depth_base=0), "--depth-base"),
    (FusionConfig(max_reproj=0), "--max-reproj"), (FusionConfig(max_depth_diff=0), "--max-depth-diff"),
    (FusionConfig(min_views=0), "--min-views"), (FusionConfig(max_spread=-1), "--max-spread"),
    (FusionConfig(mark_radius=0), "--mark-radius"), (FusionConfig(voxel=0), "--voxel"),
    (InferOptions(threads=0), "--threads"), (InferOptions(shard="1"), "--shard"), (InferOptions(shard="2/2"), "--shard"),
    (InferOptions(weights="missing.pth"), "--weights"), (InferOptions(precision="fp8"), "--precision"),
    (InferOptions(device="gpu"), "--device"),
    (InferOptions(executor="dask"), "--executor"), (InferOptions(ray_address="10.0.0.1:6379"), "--ray-address"),
])
def test_every_check_names_its_flag_not_its_field(conf, flag):
    with pytest.raises(InputError) as e:
        conf.validate()
    assert flag in e.value.message
    field = flag[2:].replace("-", "_")
    assert "_" not in field or field not in str(e.value)


def test_the_estimator_names_are_the_variants():
    from mvsrecon.model.variants import VARIANTS

    assert set(ESTIMATORS) == {"auto", "planesweep", *VARIANTS}
