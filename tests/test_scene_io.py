from __future__ import annotations

import json

import numpy as np
import pytest

from mvsrecon.errors import FormatError, InputError, WorkspaceError
from mvsrecon.io.images import write_image
from mvsrecon.scene.mvsnet import save_mvsnet_scene
from mvsrecon.scene.io import load_scene, load_scene_json, save_scene_json
from mvsrecon.scene.model import Scene, View


def _scene(tmp_path, with_points=True) -> Scene:
    rng = np.random.default_rng(3)
    views = []
    for i in range(3):
        path = tmp_path / "images" / f"v{i}.png"
        write_image(path, np.zeros((8, 10, 3), np.uint8))
        T = np.eye(4)
        T[:3, 3] = [0.1 * i, 1 / 3, 4.0]
        views.append(View(name=path.name, image_path=path, width=10, height=8,
                          K=[[9.0 + 1 / 7, 0, 4.5], [0, 9.0, 3.5], [0, 0, 1]], T=T,
                          depth_range=(1.0 + i / 3, 7.5) if i != 1 else None,
                          sources=[(j, 0.1 + j / 3) for j in range(3) if j != i],
                          point_ids=np.array([0, 2, i + 3]) if with_points and i != 2 else None,
                          camera_id=i + 1 if i else None))
    points = rng.normal(size=(6, 3)) if with_points else None
    colors = rng.integers(0, 256, (6, 3)).astype(np.uint8) if with_points else None
    return Scene(views=views, points=points, point_colors=colors, root=tmp_path)


def _assert_same(a: Scene, b: Scene) -> None:
    assert len(a) == len(b) and a.root == b.root
    for va, vb in zip(a.views, b.views):
        assert (vb.name, vb.image_path, vb.size, vb.depth_range, vb.sources, vb.camera_id) == \
               (va.name, va.image_path, va.size, va.depth_range, va.sources, va.camera_id)
        np.testing.assert_array_equal(vb.K, va.K)  # exact: JSON keeps float64 digits
        np.testing.assert_array_equal(vb.T, va.T)
        if va.point_ids is None:
            assert vb.point_ids is None
        else:
            np.testing.assert_array_equal(vb.point_ids, va.point_ids)
    for attr in ("points", "point_colors"):
        if getattr(a, attr) is None:
            assert getattr(b, attr) is None
        else:
            np.testing.assert_array_equal(getattr(b, attr), getattr(a, attr))


def test_json_round_trip_with_points(tmp_path):
    scene = _scene(tmp_path)
    save_scene_json(scene, tmp_path / "out" / "scene.json")
    assert (tmp_path / "out" / "scene.npz").is_file()
    doc = json.loads((tmp_path / "out" / "scene.json").read_text())
    assert doc["points_file"] == "scene.npz" and doc["num_points"] == 6
    _assert_same(scene, load_scene_json(tmp_path / "out" / "scene.json"))
    _assert_same(scene, load_scene(tmp_path / "out"))  # a folder holding scene.json


def test_json_round_trip_without_points(tmp_path):
    scene = _scene(tmp_path, with_points=False)
    save_scene_json(scene, tmp_path / "s.json")
    assert not (tmp_path / "s.npz").exists()
    _assert_same(scene, load_scene_json(tmp_path / "s.json"))


def test_damaged_cache_files_are_refused(tmp_path):
    save_scene_json(_scene(tmp_path), tmp_path / "s.json")
    npz = (tmp_path / "s.npz").read_bytes()
    (tmp_path / "s.npz").write_bytes(npz[:-10])
    with pytest.raises(FormatError, match="checksum"):
        load_scene_json(tmp_path / "s.json")
    (tmp_path / "s.npz").unlink()
    with pytest.raises(FormatError, match="missing"):
        load_scene_json(tmp_path / "s.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(FormatError, match="not valid JSON"):
        load_scene_json(tmp_path / "bad.json")
    doc = json.loads((tmp_path / "s.json").read_text())
    del doc["views"][1]["K"]
    doc["points_file"] = None
    (tmp_path / "k.json").write_text(json.dumps(doc))
    with pytest.raises(FormatError, match="view 1"):
        load_scene_json(tmp_path / "k.json")
    (tmp_path / "other.json").write_text('{"a": 1}')
    with pytest.raises(FormatError, match="not an mvsrecon scene"):
        load_scene_json(tmp_path / "other.json")


def test_load_scene_dispatch(tmp_path):
    scene = _scene(tmp_path)
    for v in scene.views:
        v.depth_range = (1.0, 5.0)
    save_mvsnet_scene(scene, tmp_path / "mvs", image_ext=".png")
    mvs = load_scene(tmp_path / "mvs")
    assert [v.name for v in mvs.views] == ["v0.png", "v1.png", "v2.png"]
    assert mvs.views[0].sources == scene.views[0].sources

    from mvsrecon.scene.colmap import write_colmap_model
    write_colmap_model(scene, tmp_path / "sparse")
    with pytest.raises(InputError, match="needs the folder of its images"):
        load_scene(tmp_path / "sparse")
    col = load_scene(tmp_path / "sparse", image_dir=tmp_path / "images")
    assert col.root == tmp_path / "sparse"
    np.testing.assert_allclose(col.views[2].K, scene.views[2].K, atol=1e-12)
    np.testing.assert_array_equal(col.views[1].point_ids, [0, 2, 4])

    with pytest.raises(InputError, match="not found"):
        load_scene(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(WorkspaceError, match="not a scene folder"):
        load_scene(tmp_path / "empty")
