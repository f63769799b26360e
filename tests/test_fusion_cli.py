"""`mvsrecon fuse`, `eval depth|points` and `mesh` end to end on the analytic plane workspace."""
from __future__ import annotations

import json

import numpy as np
import pytest

from cli.main import main
from fusion_scene import make_workspace
from mvsrecon.io.ply import read_ply, write_mesh_ply
from mvsrecon.scene.io import save_scene_json
from mvsrecon.stage import marker_path, write_marker

pytestmark = pytest.mark.usefixtures("one_thread")  # fusion's tensor ops are small


@pytest.fixture
def plane_ws(tmp_path):
    ws = tmp_path / "ws"
    scene, _ = make_workspace(ws, n=5, noise=5e-4, seed=4)
    scene.views = [v for v in scene.views]
    save_scene_json(scene, ws / "scene.json")
    return ws


def test_fuse_eval_mesh_commands(plane_ws, tmp_path, capsys):
    out = tmp_path / "fused" / "cloud.ply"
    main(["fuse", str(plane_ws), "--out", str(out), "--device", "cpu"])
    text = capsys.readouterr().out
    assert out.is_file() and out.with_name("cloud.ply.vis").is_file()
    assert "points written" in text and "failed consistency" in text
    main(["fuse", str(plane_ws), "--out", str(out), "--device", "cpu"])
    assert "already fused" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(["fuse", str(plane_ws), "--out", str(out), "--conf", "0.9", "--device", "cpu"])
    assert e.value.code == 2 and "--overwrite" in capsys.readouterr().err

    # the plane z = 0 as a GT mesh
    gt = tmp_path / "gt.ply"
    write_mesh_ply(gt, np.array([[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]], float), np.array([[0, 1, 2], [0, 2, 3]]))
    js = tmp_path / "points.json"
    main(["eval", "points", str(out), str(gt), "--tau", "0.01", "--json", str(js)])
    text = capsys.readouterr().out
    m = json.loads(js.read_text())
    assert "F-score" in text and m["precision"] > 0.99 and m["accuracy_mean"] < 1e-3
    assert m["points"] == len(read_ply(out)["xyz"])

    js = tmp_path / "depth.json"
    main(["eval", "depth", str(plane_ws / "depth"), str(plane_ws / "depth"), "--abs", "0.01", "--json", str(js)])
    d = json.loads(js.read_text())
    assert d["images"] == 5 and d["overall"]["abs_rel"] == 0.0 and d["overall"]["within_abs_0.01"] == 1.0
    assert "RMSE" in capsys.readouterr().out

    main(["mesh", str(out), "--depth", "5", "--trim", "0.1"])
    assert (out.parent / "mesh.ply").is_file() and "faces" in capsys.readouterr().out


def test_fuse_marking_and_read_options(plane_ws, tmp_path, capsys):
    def points(*opts):
        out = tmp_path / "_".join(o.strip("-") for o in opts) / "cloud.ply"
        main(["fuse", str(plane_ws), "--out", str(out), "--device", "cpu", "--conf", "0", *opts])
        capsys.readouterr()
        return len(read_ply(out)["xyz"]), json.loads(marker_path(out).read_text())

    n, marker = points()
    assert marker["config"]["fusion"]["mark_radius"] == 1.0 and marker["config"]["fusion"]["max_spread"] == 0.05
    nearest, marker = points("--mark-radius", "0.5")
    assert marker["config"]["fusion"]["mark_radius"] == 0.5 and nearest > 1.2 * n
    both, _ = points("--method", "static", "--min-views", "1")
    assert both > n  # surface two views agree on
    with pytest.raises(SystemExit) as e:
        main(["fuse", str(plane_ws), "--out", str(tmp_path / "x.ply"), "--mark-radius", "3", "--device", "cpu"])
    assert e.value.code == 2 and "--mark-radius" in capsys.readouterr().err


def test_two_clouds_with_other_options_share_a_folder(plane_ws, tmp_path, capsys):
    a, b = tmp_path / "clouds" / "a.ply", tmp_path / "clouds" / "b.ply"
    main(["fuse", str(plane_ws), "--out", str(a), "--device", "cpu"])
    main(["fuse", str(plane_ws), "--method", "static", "--min-views", "2", "--out", str(b), "--device", "cpu"])
    assert json.loads(marker_path(a).read_text())["config"]["fusion"]["method"] == "dynamic"
    assert json.loads(marker_path(b).read_text())["config"]["fusion"]["method"] == "static"
    assert read_ply(a)["xyz"].shape != read_ply(b)["xyz"].shape
    capsys.readouterr()
    main(["fuse", str(plane_ws), "--method", "static", "--min-views", "2", "--out", str(b), "--device", "cpu"])
    assert "already fused" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(["fuse", str(plane_ws), "--out", str(b), "--device", "cpu"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "--method" in err and "--min-views" in err and "--overwrite" in err


def test_fusing_again_after_the_depth_maps_changed_says_so(plane_ws, tmp_path, capsys):
    out = tmp_path / "cloud.ply"
    main(["fuse", str(plane_ws), "--out", str(out), "--device", "cpu"])
    write_marker(plane_ws, "depth", {"depth": {"num_src": 3}})  # the depth stage was redone with other options
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["fuse", str(plane_ws), "--out", str(out), "--device", "cpu"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "the depth maps changed" in err and "--overwrite" in err
    main(["fuse", str(plane_ws), "--out", str(out), "--device", "cpu", "--overwrite"])
    assert json.loads(marker_path(out).read_text())["config"]["depth_stage"] is not None


def test_views_with_short_source_lists_are_named_in_the_summary(plane_ws, tmp_path):
    from mvsrecon.depth.workspace import load
    from mvsrecon.fusion import FusionConfig, run_fusion

    scene = load(plane_ws)
    scene.views[0].sources = scene.views[0].sources[:2]
    save_scene_json(scene, plane_ws / "scene.json")
    summary = run_fusion(FusionConfig(num_src=4), plane_ws, tmp_path / "c.ply", device="cpu")
    assert (summary.num_src, summary.fewest_sources, summary.short_views) == (4, 2, 1)
    assert len(summary.warnings) == 1
    assert summary.warnings[0].startswith("1 of 5 views rank fewer than 4 source views with a depth map (fewest: 2)")


def test_fuse_command_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["fuse", str(tmp_path), "--device", "cpu"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "no scene.json" in err and "mvsrecon infer WORKSPACE" in err
    with pytest.raises(SystemExit) as e:
        main(["eval", "points", str(tmp_path / "none.ply"), str(tmp_path)])
    assert e.value.code == 2
