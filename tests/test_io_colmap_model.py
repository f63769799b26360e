from __future__ import annotations

import shutil

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from mvsrecon.errors import FormatError, WorkspaceError  # noqa: E402
from mvsrecon.io.colmap_model import read_colmap_model  # noqa: E402
from mvsrecon.scene.colmap import reconstruction_from_scene, scene_from_reconstruction, write_colmap_model  # noqa: E402
from mvsrecon.io.images import write_image  # noqa: E402
from mvsrecon.scene.model import Scene, View  # noqa: E402


def _look_at(center, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    """World-to-camera T of a camera at ``center`` looking at ``target`` (y down)."""
    center = np.asarray(center, float)
    z = np.asarray(target, float) - center
    z /= np.linalg.norm(z)
    x = np.cross([0.0, -1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ center
    return T


def _scene(image_dir, names=("c.png", "a.png", "d.png", "b.png")) -> Scene:
    """4 views (two share intrinsics) around 30 points near the origin; images written."""
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.5, 0.5, (30, 3))
    colors = rng.integers(0, 256, (30, 3)).astype(np.uint8)
    K_shared = [[40.0, 0, 31.5], [0, 41.0, 23.5], [0, 0, 1]]
    views = []
    for i, name in enumerate(names):
        angle = 0.4 * i
        K = K_shared if i < 2 else [[35.0 + i, 0, 30.25], [0, 35.0 + i, 22.0], [0, 0, 1]]
        write_image(image_dir / name, np.zeros((48, 64, 3), np.uint8))
        views.append(View(name=name, image_path=image_dir / name, width=64, height=48, K=K,
                          T=_look_at([4 * np.sin(angle), -0.3, -4 * np.cos(angle)]),
                          point_ids=np.sort(rng.choice(30, 20, replace=False)),
                          camera_id=7 if i < 2 else None))
    return Scene(views=views, points=points, point_colors=colors)


@pytest.mark.parametrize("binary", [True, False])
def test_scene_model_scene_round_trip(tmp_path, binary):
    scene = _scene(tmp_path / "images")
    model = write_colmap_model(scene, tmp_path / "sparse", binary=binary)
    ext = "bin" if binary else "txt"
    assert all((model / f"{n}.{ext}").is_file() for n in ("cameras", "images", "points3D"))
    rec = read_colmap_model(model)
    assert rec.num_cameras() == 3  # the two views with camera_id 7 share one camera
    back = scene_from_reconstruction(rec, tmp_path / "images")
    by_name = {v.name: v for v in scene.views}
    assert [v.name for v in back.views] == sorted(by_name)  # sorted by name, not by image id
    for b in back.views:
        a = by_name[b.name]
        assert b.image_path == a.image_path and b.size == a.size
        np.testing.assert_allclose(b.K, a.K, atol=1e-12)
        np.testing.assert_allclose(b.T, a.T, atol=1e-12)
        np.testing.assert_array_equal(b.point_ids, a.point_ids)
        assert b.camera_id is not None
    assert by_name["c.png"].camera_id == 7 and back.view("c.png").camera_id == 7
    assert back.view("a.png").camera_id == 7
    np.testing.assert_allclose(back.points, scene.points, atol=1e-12)
    np.testing.assert_array_equal(back.point_colors, scene.point_colors)


def test_principal_point_shift_and_consistent_observations(tmp_path):
    scene = _scene(tmp_path / "images")
    rec = reconstruction_from_scene(scene)
    cam = rec.camera(7)
    assert cam.model.name == "PINHOLE"
    np.testing.assert_allclose(cam.params, [40.0, 41.0, 32.0, 24.0])  # cx, cy + 0.5
    for image in rec.images.values():
        view = scene.view(image.name)
        observed = [p for p in image.points2D if p.has_point3D()]
        assert len(observed) == len(view.point_ids)
        for p in observed:  # each 2D point is its 3D point projected by COLMAP itself
            xyz = rec.points3D[p.point3D_id].xyz
            np.testing.assert_allclose(image.project_point(xyz), p.xy, atol=1e-9)
    # the tracks list exactly the views that observe each point
    for pid, point in rec.points3D.items():
        seen = sorted(rec.image(el.image_id).name for el in point.track.elements)
        assert seen == sorted(v.name for v in scene.views if pid - 1 in v.point_ids)


def test_image_ids_out_of_name_order(tmp_path):
    """A model whose image ids follow database order, not names: views still sorted by name."""
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=3, model="SIMPLE_PINHOLE", width=20,
                                                    height=10, params=[30.0, 10.0, 5.0]))
    names = {1: "z.jpg", 2: "m.jpg", 3: "a.jpg"}
    for image_id, name in names.items():
        image = pycolmap.Image(name=name, keypoints=np.array([[1.0, 2.0]]), camera_id=3, image_id=image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)),
                                                                  np.array([image_id, 0.0, 0.0])))
    track = pycolmap.Track()
    track.add_element(1, 0)  # only z.jpg sees the point
    rec.add_point3D(np.array([0.0, 0.0, 5.0]), track)
    scene = scene_from_reconstruction(rec, tmp_path, check_images=False)
    assert [v.name for v in scene.views] == ["a.jpg", "m.jpg", "z.jpg"]
    assert [v.t[0] for v in scene.views] == [3.0, 2.0, 1.0]
    np.testing.assert_array_equal(scene.views[0].K, [[30, 0, 9.5], [0, 30, 4.5], [0, 0, 1]])
    assert [len(v.point_ids) for v in scene.views] == [0, 0, 1]


def test_distorted_camera_is_refused(tmp_path):
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=1, model="SIMPLE_RADIAL", width=20,
                                                    height=10, params=[30.0, 10.0, 5.0, 0.01]))
    rec.add_image_with_trivial_frame(pycolmap.Image(name="a.jpg", camera_id=1, image_id=1),
                                     pycolmap.Rigid3d())
    with pytest.raises(WorkspaceError, match="SIMPLE_RADIAL") as e:
        scene_from_reconstruction(rec, tmp_path, check_images=False)
    assert "undistort" in e.value.fix


def test_image_checks(tmp_path):
    scene = _scene(tmp_path / "images")
    rec = read_colmap_model(write_colmap_model(scene, tmp_path / "sparse"))
    with pytest.raises(WorkspaceError, match="missing"):
        scene_from_reconstruction(rec, tmp_path / "elsewhere")
    write_image(tmp_path / "images" / "b.png", np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(WorkspaceError, match="10x10 but its COLMAP camera is 64x48"):
        scene_from_reconstruction(rec, tmp_path / "images")


def test_missing_and_corrupt_models(tmp_path):
    with pytest.raises(WorkspaceError, match="not found"):
        read_colmap_model(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(WorkspaceError, match="no model files"):
        read_colmap_model(tmp_path / "empty")
    model = write_colmap_model(_scene(tmp_path / "images"), tmp_path / "ws" / "sparse" / "0")
    with pytest.raises(WorkspaceError) as e:  # the parent of the model folder
        read_colmap_model(tmp_path / "ws" / "sparse")
    assert "sparse/0" in e.value.fix
    for name in ("cameras", "images", "points3D", "frames"):
        bad = tmp_path / f"bad_{name}"
        shutil.copytree(model, bad)
        data = (bad / f"{name}.bin").read_bytes()
        (bad / f"{name}.bin").write_bytes(data[: len(data) // 2 + 3])  # truncated mid-record
        with pytest.raises(FormatError) as e:
            read_colmap_model(bad)
        assert e.value.path == bad / f"{name}.bin"
    partial = tmp_path / "partial"
    shutil.copytree(model, partial)
    (partial / "points3D.bin").unlink()
    with pytest.raises(WorkspaceError, match="found only"):
        read_colmap_model(partial)
    text = write_colmap_model(_scene(tmp_path / "images"), tmp_path / "txt", binary=False)
    (text / "cameras.txt").write_text("1 PINHOLE sixty-four 48 1 1 1 1\n")
    with pytest.raises(FormatError, match="cannot read COLMAP model"):
        read_colmap_model(text)


def test_rewrite_in_other_format_replaces_old_files(tmp_path):
    scene = _scene(tmp_path / "images")
    write_colmap_model(scene, tmp_path / "m", binary=True)
    write_colmap_model(scene, tmp_path / "m", binary=False)
    assert not list((tmp_path / "m").glob("*.bin"))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp")]
    assert read_colmap_model(tmp_path / "m").num_images() == 4
