"""Workspace detection and import: COLMAP sparse, COLMAP dense, MVSNet, SfM stage folders."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from mvsrecon.errors import InputError, WorkspaceError
from mvsrecon.stage import write_marker
from mvsrecon.scene.importer import find_workspace, import_workspace


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """A small rendered scene: images/ + sparse/ (true PINHOLE cameras and sparse points)."""
    from mvsrecon.synthetic import SyntheticConfig, run_synthetic

    out = tmp_path_factory.mktemp("syn") / "scene"
    run_synthetic(SyntheticConfig(seed=1, views=5, width=160, height=120), out)
    return out


def test_colmap_sparse_workspace(synthetic):
    assert find_workspace(synthetic).kind == "colmap_sparse"
    scene = import_workspace(synthetic)
    assert len(scene.views) == 5 and scene.points is not None and len(scene.points) > 100
    assert all(len(v.point_ids) > 20 for v in scene.views)
    # the model folder itself, and the sparse/0 layout, are accepted too
    assert find_workspace(synthetic / "sparse").root == synthetic


def test_sparse_n_layout_picks_a_model(synthetic, tmp_path):
    ws = tmp_path / "ws"
    shutil.copytree(synthetic / "images", ws / "images")
    shutil.copytree(synthetic / "sparse", ws / "sparse" / "0")
    found = find_workspace(ws)
    assert found.kind == "colmap_sparse" and found.model_dir == ws / "sparse" / "0"
    assert len(import_workspace(ws).views) == 5


def test_dense_and_mvsnet_workspaces(synthetic, tmp_path):
    from mvsrecon.scene.prepare import PrepareConfig, prepare_scene
    from mvsrecon.scene.stage import run_prepare
    from mvsrecon.sfm.colmap import undistort

    dense = undistort(synthetic / "sparse", synthetic / "images", tmp_path / "dense")
    assert find_workspace(dense).kind == "colmap_dense"
    scene = import_workspace(dense)
    assert len(scene.views) == 5 and scene.views[0].image_path.parent == dense / "images"

    out = tmp_path / "mvsnet"
    run_prepare(PrepareConfig(num_src=3), dense, out)
    assert find_workspace(out).kind == "mvsnet"
    mv = import_workspace(out)
    assert [v.name for v in mv.views] == [v.name for v in scene.views]
    assert all(v.depth_range is not None for v in mv.views)
    # pair.txt keeps every view's full ranked list, not only its best num_src
    prepare_scene(scene, PrepareConfig(num_src=3))
    assert [[j for j, _ in v.sources] for v in mv.views] == [[j for j, _ in v.sources] for v in scene.views]
    assert max(len(v.sources) for v in mv.views) > 3
    for a, b in zip(mv.views, scene.views):
        assert np.allclose(a.T, b.T) and np.allclose(a.K, b.K)


def test_sfm_stage_folder_reads_as_its_dense_workspace(synthetic, tmp_path):
    from mvsrecon.sfm.colmap import undistort

    undistort(synthetic / "sparse", synthetic / "images", tmp_path / "dense")
    write_marker(tmp_path, "sfm", {"x": 1}, complete=False)
    with pytest.raises(WorkspaceError, match="unfinished"):
        find_workspace(tmp_path)
    write_marker(tmp_path, "sfm", {"x": 1}, complete=True)
    ws = find_workspace(tmp_path)
    assert ws.kind == "colmap_dense" and ws.root == tmp_path / "dense"


def test_distorted_model_is_undistorted_into_a_sibling_folder(synthetic, tmp_path):
    import pycolmap

    from mvsrecon.io.colmap_model import read_colmap_model

    ws = tmp_path / "ws"
    shutil.copytree(synthetic / "images", ws / "images")
    rec = read_colmap_model(synthetic / "sparse")
    for cid in list(rec.cameras.keys()):
        cam = rec.cameras[cid]
        f, cx, cy = cam.params[0], cam.params[2], cam.params[3]
        cam.model = pycolmap.CameraModelId.SIMPLE_RADIAL
        cam.params = [f, cx, cy, 0.05]
        rec.cameras[cid] = cam
    (ws / "sparse").mkdir()
    rec.write_binary(str(ws / "sparse"))

    scene = import_workspace(ws)
    assert (ws / "undistorted" / "images").is_dir() and (ws / "undistorted" / "stage.json").is_file()
    assert all(v.image_path.parent == ws / "undistorted" / "images" for v in scene.views)
    undistorted = read_colmap_model(ws / "undistorted" / "sparse")
    assert {c.model_name for c in undistorted.cameras.values()} <= {"PINHOLE", "SIMPLE_PINHOLE"}
    # a second import reuses the undistorted folder
    stamp = (ws / "undistorted" / "stage.json").stat().st_mtime_ns
    import_workspace(ws)
    assert (ws / "undistorted" / "stage.json").stat().st_mtime_ns == stamp


def test_unknown_layout_says_what_is_missing(tmp_path):
    (tmp_path / "images").mkdir()
    (tmp_path / "notes.txt").write_text("hi")
    with pytest.raises(WorkspaceError) as e:
        find_workspace(tmp_path).kind
    text = str(e.value)
    assert "stereo/" in text and "sparse/ or sparse/0/" in text and "cams/" in text and "pair.txt" in text
    assert "notes.txt" in text  # says what it found
    with pytest.raises(InputError, match="not found"):
        find_workspace(tmp_path / "nope").kind
    with pytest.raises(InputError, match="got a file"):
        find_workspace(tmp_path / "notes.txt").kind


def test_exif_rotated_images_are_refused(synthetic, tmp_path):
    from PIL import Image

    ws = tmp_path / "ws"
    shutil.copytree(synthetic, ws)
    first = sorted((ws / "images").iterdir())[0]
    with Image.open(first) as img:
        exif = Image.Exif()
        exif[0x0112] = 3  # rotated 180 degrees: same size, other pixels
        img.save(first.with_suffix(".tmp.png"), exif=exif.tobytes())
    first.with_suffix(".tmp.png").replace(first)
    with pytest.raises(WorkspaceError, match="EXIF rotation"):
        import_workspace(ws)
