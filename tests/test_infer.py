"""The depth stage over a whole synthetic workspace: both output formats, resume, kill -9, bad inputs."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mvsrecon.depth.planesweep import PlaneSweepEstimator
from mvsrecon.errors import StageConfigError, WorkspaceError
from mvsrecon.io.colmap_dense import read_colmap_array
from mvsrecon.io.pfm import read_pfm
from mvsrecon.config import to_dict
from mvsrecon.depth.stage import DepthConfig, run_depth
from mvsrecon.depth.workspace import record_path, view_paths
from mvsrecon.pipeline.infer import load_scene_for_depth
from mvsrecon.scene.prepare import PrepareConfig
from mvsrecon.stage import read_marker
from mvsrecon.synthetic import SyntheticConfig, run_synthetic

SIZE = (160, 120)


def fast_estimator():
    return PlaneSweepEstimator()


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("syn") / "scene"
    run_synthetic(SyntheticConfig(seed=2, views=6, width=SIZE[0], height=SIZE[1]), out)
    return out


@pytest.fixture(scope="module")
def depth_run(scene_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("depth") / "out"
    scene, report = load_scene_for_depth(scene_dir, PrepareConfig(num_src=4))
    assert report is not None  # the synthetic workspace has points but no ranges: prepared on the fly
    conf = DepthConfig(num_src=4)
    summary = run_depth(conf, scene, out, estimator=fast_estimator())
    assert conf == DepthConfig(num_src=4)  # not mutated
    return scene, out, summary


def test_every_view_gets_outputs_in_both_formats(depth_run, scene_dir):
    scene, out, summary = depth_run
    marker = read_marker(out)
    assert marker["complete"] and marker["summary"] == to_dict(summary)
    assert summary.complete and summary.estimator == "planesweep" and summary.depth_maps == len(scene.views)
    assert sorted(summary.computed) == sorted(v.name for v in scene.views)
    assert marker["config"]["depth"] == {"estimator": "planesweep", "num_src": 4, "max_size": None}
    assert marker["config"]["settings"] == to_dict(summary.settings) == to_dict(PlaneSweepEstimator().settings())
    errors = []
    for v in scene.views:
        paths = view_paths(out, v.name)
        assert all(p.is_file() for p in paths.values()), v.name
        depth = read_pfm(paths["depth"])
        conf = read_pfm(paths["confidence"])
        assert depth.shape == (v.height, v.width) and np.isfinite(depth).all()
        assert ((conf >= 0) & (conf <= 1)).all()
        assert np.array_equal(read_colmap_array(paths["colmap_depth"]), depth)
        normal = read_colmap_array(paths["colmap_normal"])
        assert normal.shape == (v.height, v.width, 3)
        ok = depth > 0
        assert np.allclose(np.linalg.norm(normal[ok], axis=-1)[np.linalg.norm(normal[ok], axis=-1) > 0], 1, atol=1e-4)
        rec = json.loads(record_path(out, v.name).read_text())
        assert rec["estimator"] == "planesweep" and len(rec["sources"]) == 4
        gt = read_pfm(scene_dir / "gt" / "depth" / f"{v.name}.pfm")
        both = ok & (gt > 0) & (conf >= 0.5)
        errors.append(np.median(np.abs(depth[both] - gt[both]) / gt[both]))
    assert np.median(errors) < 0.02  # real depth, not noise (the quality bar is tested in test_planesweep)


def test_colmap_bins_read_by_pycolmap_equal_our_depth(depth_run):
    import pycolmap

    scene, out, _ = depth_run
    v = scene.views[0]
    dm = pycolmap.DepthMap()
    dm.read(str(view_paths(out, v.name)["colmap_depth"]))
    ours = read_pfm(view_paths(out, v.name)["depth"])
    assert (dm.width, dm.height) == (v.width, v.height)
    assert np.array_equal(dm.to_array(), ours)


def test_pycolmap_stereo_fusion_runs_on_our_maps(depth_run, scene_dir, tmp_path):
    import pycolmap

    from mvsrecon.eval.ground_truth import mesh_distances
    from mvsrecon.io.ply import read_ply

    scene, out, _ = depth_run
    ply = tmp_path / "colmap_fused.ply"
    opts = pycolmap.StereoFusionOptions()
    opts.min_num_pixels = 2
    pycolmap.stereo_fusion(str(ply), str(out), input_type="photometric", output_type="PLY", options=opts)
    pts = read_ply(ply)["xyz"]
    assert len(pts) > 500
    gt = json.loads((scene_dir / "gt" / "scene.json").read_text())
    # near the ground truth: the median distance to the GT mesh is a small fraction of the extent
    mesh = read_ply(scene_dir / "gt" / "mesh.ply")
    d = mesh_distances(pts, mesh["xyz"], mesh["faces"])
    assert np.median(d) < 0.01 * gt["extent"]


def test_rerun_skips_and_changed_config_is_refused(depth_run):
    scene, out, _ = depth_run
    before = {p: p.stat().st_mtime_ns for p in (out / "depth").iterdir()}
    events = []
    again = run_depth(DepthConfig(num_src=4), scene, out, estimator=fast_estimator(), progress=events.append)
    assert before == {p: p.stat().st_mtime_ns for p in (out / "depth").iterdir()}
    assert [(e.stage, e.kind, e.status) for e in events] == [("depth", "end", "skipped")]
    assert again.complete and not again.computed and len(again.reused) == len(scene.views)
    with pytest.raises(StageConfigError, match="--num-src"):
        run_depth(DepthConfig(num_src=3), scene, out, estimator=fast_estimator())


def test_corrupt_file_from_a_crash_is_detected_and_redone(depth_run, tmp_path):
    scene, out, _ = depth_run
    work = tmp_path / "copy"
    shutil.copytree(out, work)
    (work / "stage.json").unlink()  # as if the crash came before the marker
    name = scene.views[1].name
    target = view_paths(work, name)["depth"]
    target.write_bytes(target.read_bytes()[:100])  # a half-written file
    untouched = view_paths(work, scene.views[2].name)["depth"].stat().st_mtime_ns
    summary = run_depth(DepthConfig(num_src=4), scene, work, estimator=fast_estimator())
    assert list(summary.computed) == [name] and len(summary.reused) == len(scene.views) - 1
    assert np.array_equal(read_pfm(target), read_pfm(view_paths(out, name)["depth"]))
    assert view_paths(work, scene.views[2].name)["depth"].stat().st_mtime_ns == untouched
    assert read_marker(work)["complete"]


def test_rerun_of_a_finished_stage_repairs_a_truncated_view(depth_run, tmp_path):
    scene, out, _ = depth_run
    work = tmp_path / "finished"
    shutil.copytree(out, work, copy_function=shutil.copy2)  # times kept: the stat fast path is what is tested
    name = scene.views[3].name
    target = view_paths(work, name)["depth"]
    target.write_bytes(target.read_bytes()[:-64])  # truncated after the marker said complete
    events = []
    summary = run_depth(DepthConfig(num_src=4), scene, work, estimator=fast_estimator(), progress=events.append)
    assert list(summary.computed) == [name] and len(summary.reused) == len(scene.views) - 1 and summary.complete
    assert any(e.kind == "message" and name in e.name for e in events)
    assert target.read_bytes() == view_paths(out, name)["depth"].read_bytes()
    assert read_marker(work)["complete"]


def test_fuse_names_a_damaged_view_and_the_command_that_repairs_it(depth_run, tmp_path):
    from mvsrecon.errors import FormatError
    from mvsrecon.fusion import FusionConfig, run_fusion

    scene, out, _ = depth_run
    work = tmp_path / "damaged"
    shutil.copytree(out, work)
    name = scene.views[2].name
    target = view_paths(work, name)["confidence"]
    target.write_bytes(target.read_bytes()[:-64])
    with pytest.raises(FormatError, match=f"confidence map of view {name} is damaged") as e:
        run_fusion(FusionConfig(), work, work / "fused.ply")
    assert "mvsrecon infer" in e.value.fix


def test_shards_merge_without_an_extra_step(depth_run, tmp_path):
    scene, out, _ = depth_run
    work = tmp_path / "sharded"
    half = run_depth(DepthConfig(num_src=4), scene, work, estimator=fast_estimator(), shard=(0, 2))
    assert read_marker(work) is None and not half.complete  # half the views: the stage is not complete yet
    rest = run_depth(DepthConfig(num_src=4), scene, work, estimator=fast_estimator(), shard=(1, 2))
    assert read_marker(work)["complete"] and rest.complete and rest.depth_maps == len(scene.views)
    for v in scene.views:
        assert np.array_equal(read_pfm(view_paths(work, v.name)["depth"]), read_pfm(view_paths(out, v.name)["depth"]))


def _infer_cmd(scene_dir, out):
    return [sys.executable, "-m", "cli.main", "infer", str(scene_dir), "--out", str(out), "--num-src", "3",
            "--estimator", "planesweep", "--threads", "1"]


@pytest.mark.slow
def test_kill_9_mid_stage_then_rerun_equals_an_uninterrupted_run(scene_dir, tmp_path):
    ref, killed = tmp_path / "ref", tmp_path / "killed"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    subprocess.run(_infer_cmd(scene_dir, ref), check=True, capture_output=True, env=env)
    proc = subprocess.Popen(_infer_cmd(scene_dir, killed), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=env)
    deadline = time.time() + 120
    while time.time() < deadline and len(list((killed / "views").glob("*.json"))) < 2:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert read_marker(killed) is None  # killed before the end
    subprocess.run(_infer_cmd(scene_dir, killed), check=True, capture_output=True, env=env)
    for p in sorted((ref / "depth").iterdir()):
        assert np.array_equal(read_pfm(p), read_pfm(killed / "depth" / p.name)), p.name
        assert np.array_equal(read_pfm(ref / "confidence" / p.name), read_pfm(killed / "confidence" / p.name))


def test_bad_workspaces_give_clear_errors(scene_dir, tmp_path):
    from mvsrecon.errors import MvsreconError

    broken = tmp_path / "broken"
    shutil.copytree(scene_dir, broken)
    first = sorted((broken / "images").iterdir())[0]
    first.unlink()
    with pytest.raises(MvsreconError, match=first.name):
        load_scene_for_depth(broken, PrepareConfig(num_src=4))
    resized = tmp_path / "resized"
    shutil.copytree(scene_dir, resized)
    from mvsrecon.io.images import read_image, write_image

    img = sorted((resized / "images").iterdir())[0]
    write_image(img, read_image(img)[:, :100])
    with pytest.raises(WorkspaceError, match="size"):
        load_scene_for_depth(resized, PrepareConfig(num_src=4))
    (tmp_path / "nothing_here").mkdir()
    with pytest.raises(WorkspaceError, match="images"):
        load_scene_for_depth(tmp_path / "nothing_here", PrepareConfig(num_src=4))


def test_fuse_with_more_sources_than_infer_uses_the_full_ranked_lists(scene_dir, tmp_path, capsys):
    """scene.json keeps every ranked source, so `fuse --num-src 4` after `infer --num-src 2` checks 4."""
    from cli.main import main
    from mvsrecon.depth.workspace import load
    from mvsrecon.stage import marker_path

    ws = tmp_path / "ws"
    main(["infer", str(scene_dir), "--out", str(ws), "--num-src", "2", "--estimator", "planesweep", "--threads", "1"])
    scene = load(ws)
    assert all(len(v.sources) == len(scene.views) - 1 for v in scene.views)  # every view ranks all the others
    assert all(len(json.loads(record_path(ws, v.name).read_text())["sources"]) == 2 for v in scene.views)
    out = ws / "four.ply"
    main(["fuse", str(ws), "--num-src", "4", "--out", str(out), "--device", "cpu"])
    marker = json.loads(marker_path(out).read_text())
    assert marker["config"]["fusion"]["num_src"] == 4 and marker["summary"]["num_src"] == 4
    assert marker["summary"]["fewest_sources"] == 4 and not marker["summary"]["warnings"]
    # more than the scene has: all 5 others are used, and the summary says why not more
    out = ws / "eight.ply"
    capsys.readouterr()
    main(["fuse", str(ws), "--num-src", "8", "--out", str(out), "--device", "cpu"])
    summary = json.loads(marker_path(out).read_text())["summary"]
    assert summary["num_src"] == len(scene.views) - 1
    assert summary["warnings"] == ["--num-src 8: the workspace has 6 views with depth maps, so each view was "
                                   "checked against at most 5 others"]
    assert summary["warnings"][0] in capsys.readouterr().out


def test_preparation_is_a_cached_stage_of_infer(scene_dir, tmp_path):
    from mvsrecon.pipeline.infer import infer_workspace
    from mvsrecon.pipeline.options import InferOptions

    out = tmp_path / "ws"
    opts = InferOptions(device="cpu", threads=1)
    conf = DepthConfig(estimator="planesweep", num_src=2)
    first = infer_workspace(conf, scene_dir, out, options=opts)
    assert first.prepare is not None and len(first.prepare.views) == 6
    assert read_marker(out / "prepare")["summary"]["pairs_scored"] == first.prepare.pairs_scored
    events = []
    again = infer_workspace(conf, scene_dir, out, options=opts, progress=events.append)
    assert to_dict(again.prepare) == to_dict(first.prepare) and again.depth.reused
    assert any(e.stage == "prepare" and e.kind == "end" and e.status == "skipped" for e in events)
    with pytest.raises(StageConfigError, match="changed: --depth-margin"):
        infer_workspace(conf, scene_dir, out, prepare=PrepareConfig(num_src=2, depth_margin=0.5), options=opts)


def test_infer_command_rerun_repairs_a_truncated_depth_file(scene_dir, tmp_path):
    out = tmp_path / "ws"
    first = subprocess.run(_infer_cmd(scene_dir, out), capture_output=True, text=True)
    assert first.returncode == 0, first.stderr
    name = sorted(p.name for p in (out / "depth").iterdir())[0][:-len(".pfm")]
    target = view_paths(out, name)["depth"]
    good = target.read_bytes()
    target.write_bytes(good[:len(good) // 2])
    again = subprocess.run(_infer_cmd(scene_dir, out), capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    assert name in again.stdout + again.stderr and target.read_bytes() == good
