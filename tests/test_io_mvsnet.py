from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from mvsrecon.errors import FormatError, InputError, WorkspaceError
from mvsrecon.io.images import read_image, write_image
from mvsrecon.io.mvsnet import MvsnetCam, read_cam_file, read_pair_file, write_cam_file, write_pair_file
from mvsrecon.scene.model import Scene, View
from mvsrecon.scene.mvsnet import load_mvsnet_scene, save_mvsnet_scene, view_cam


def _pose(angle: float, t) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = t
    return T


def _scene(tmp_path, n=3, suffix=".png") -> Scene:
    rng = np.random.default_rng(0)
    views = []
    for i in range(n):
        path = tmp_path / "src" / f"photo_{chr(97 + i)}{suffix}"
        write_image(path, rng.integers(0, 255, (12, 16, 3)).astype(np.uint8))
        K = [[20.0 + i, 0, 7.5], [0, 21.0, 5.25], [0, 0, 1]]
        views.append(View(name=path.name, image_path=path, width=16, height=12, K=K,
                          T=_pose(0.1 * i, [0.1 * i, -0.2, 1.0 / 3.0]),
                          depth_range=(0.5 + i, 4.25 + i),
                          sources=[(j, 1.0 / (1 + abs(i - j))) for j in range(n) if j != i]))
    return Scene(views=views)


def test_cam_file_round_trip_and_fixed_line_layout(tmp_path):
    cam = MvsnetCam(T=_pose(0.3, [1 / 3, 2.0, -1e-9]), K=[[500.1, 0, 319.5], [0, 500.2, 239.5], [0, 0, 1]],
                    depth_min=0.425, depth_interval=0.01, depth_num=192, depth_max=2.335)
    write_cam_file(tmp_path / "c.txt", cam)
    back = read_cam_file(tmp_path / "c.txt")
    np.testing.assert_array_equal(back.T, cam.T)
    np.testing.assert_array_equal(back.K, cam.K)
    assert (back.depth_min, back.depth_interval, back.depth_num, back.depth_max) == (0.425, 0.01, 192, 2.335)
    # the positions MVSNet-style readers index into
    lines = (tmp_path / "c.txt").read_text().splitlines()
    assert lines[0] == "extrinsic" and lines[5] == "" and lines[6] == "intrinsic" and lines[10] == ""
    np.testing.assert_array_equal(np.array(" ".join(lines[1:5]).split(), float).reshape(4, 4), cam.T)
    np.testing.assert_array_equal(np.array(" ".join(lines[7:10]).split(), float).reshape(3, 3), cam.K)
    assert lines[11].split() == ["0.425", "0.01", "192", "2.335"]


def test_depth_range_conventions(tmp_path):
    base = "extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsic\n1 0 0\n0 1 0\n0 0 1\n\n"
    for depth_line, expected in [("2 0.5", (2.0, 2.0 + 0.5 * 191)),
                                 ("2 0.5 11", (2.0, 7.0)),
                                 ("2 0.5 11 9", (2.0, 9.0))]:
        (tmp_path / "c.txt").write_text(base + depth_line + "\n")
        assert read_cam_file(tmp_path / "c.txt").depth_range() == pytest.approx(expected)
    view = View("a", "a.png", 4, 4, np.eye(3), np.eye(4), depth_range=(1.0, 3.0))
    cam = view_cam(view, depth_num=5)
    assert cam.depth_interval == 0.5 and cam.depth_max == 3.0 and cam.depth_num == 5


@pytest.mark.parametrize("text, line", [
    ("extrinsic\n1 0 0 0\n0 1 0 0\n0 0 x 0\n0 0 0 1\n\nintrinsic\n1 0 0\n0 1 0\n0 0 1\n\n1 2\n", 4),
    ("extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsics?\n1 0 0\n0 1 0\n0 0 1\n\n1 2\n", 7),
    ("extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsic\n1 0 0\n0 1\n0 0 1\n\n1 2\n", 9),
    ("extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsic\n1 0 0\n0 1 0\n0 0 1\n\n1\n", 12),
    ("extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsic\n1 0 0\n0 1 0\n0 0 1\n", 11),
    ("extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsic\n1 0 0\n0 1 0\n0 0 1\n\n1 2 3.5\n", 12),
    ("1 0 0 0\n", 1),
])
def test_malformed_cam_file_names_the_line(tmp_path, text, line):
    path = tmp_path / "00000003_cam.txt"
    path.write_text(text)
    with pytest.raises(FormatError, match=f"line {line}:") as e:
        read_cam_file(path)
    assert e.value.path == path


def test_pair_file_round_trip_and_errors(tmp_path):
    pairs = [(0, [(1, 0.5), (2, 123.25)]), (1, []), (2, [(0, 1e-3)])]
    write_pair_file(tmp_path / "pair.txt", pairs)
    assert (tmp_path / "pair.txt").read_text().splitlines()[:3] == ["3", "0", "2 1 0.5 2 123.25"]
    assert read_pair_file(tmp_path / "pair.txt") == pairs
    (tmp_path / "bad.txt").write_text("2\n0\n2 1 0.5\n1\n0\n")
    with pytest.raises(FormatError, match="line 3:"):
        read_pair_file(tmp_path / "bad.txt")
    (tmp_path / "short.txt").write_text("2\n0\n1 1 0.5\n")
    with pytest.raises(FormatError, match="line 4:"):
        read_pair_file(tmp_path / "short.txt")
    with pytest.raises(InputError, match="not found"):
        read_pair_file(tmp_path / "missing.txt")


def test_scene_round_trip(tmp_path):
    scene = _scene(tmp_path, suffix=".png")
    out = save_mvsnet_scene(scene, tmp_path / "mvs", depth_num=64, image_ext=".png")
    assert sorted(p.name for p in (out / "images").iterdir()) == [f"{i:08d}.png" for i in range(3)]
    assert json.loads((out / "names.json").read_text())["00000001"] == "photo_b.png"
    # same format: bytes copied, not re-encoded
    assert (out / "images" / "00000002.png").read_bytes() == scene.views[2].image_path.read_bytes()
    back = load_mvsnet_scene(out)
    assert back.root == out and len(back) == 3
    for a, b in zip(scene.views, back.views):
        assert b.name == a.name and b.size == a.size
        np.testing.assert_array_equal(b.K, a.K)
        np.testing.assert_array_equal(b.T, a.T)
        assert b.depth_range == pytest.approx(a.depth_range, rel=1e-12)
        assert b.sources == a.sources
        np.testing.assert_array_equal(read_image(b.image_path), read_image(a.image_path))


def test_export_reencodes_other_formats_and_rotated_jpegs(tmp_path):
    scene = _scene(tmp_path, n=2, suffix=".png")
    out = save_mvsnet_scene(scene, tmp_path / "mvs")
    assert Image.open(out / "images" / "00000000.jpg").format == "JPEG"
    # a JPEG with an EXIF rotation is decoded upright and re-encoded, so the cams stay valid
    rotated = tmp_path / "rot.jpg"
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.fromarray(np.zeros((16, 12, 3), np.uint8)).save(rotated, exif=exif)  # shown as 16x12
    view = View("rot.jpg", rotated, 16, 12, np.eye(3), np.eye(4), depth_range=(1, 2))
    save_mvsnet_scene(Scene([view]), tmp_path / "rot_out")
    exported = tmp_path / "rot_out" / "images" / "00000000.jpg"
    assert exported.read_bytes() != rotated.read_bytes()
    assert Image.open(exported).size == (16, 12)
    assert load_mvsnet_scene(tmp_path / "rot_out").views[0].size == (16, 12)


def test_export_errors(tmp_path):
    scene = _scene(tmp_path, n=2)
    scene.views[1].depth_range = None
    with pytest.raises(WorkspaceError, match="depth range"):
        save_mvsnet_scene(scene, tmp_path / "out")
    assert not (tmp_path / "out").exists()  # nothing written before the check
    scene.views[1].depth_range = (1.0, 2.0)
    scene.views[0].width = 99
    with pytest.raises(InputError, match="scene says"):
        save_mvsnet_scene(scene, tmp_path / "out2")


def test_load_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_mvsnet_scene(tmp_path / "nope")
    (tmp_path / "f" / "cams").mkdir(parents=True)
    with pytest.raises(WorkspaceError, match="images/"):
        load_mvsnet_scene(tmp_path / "f")
    out = save_mvsnet_scene(_scene(tmp_path, n=2), tmp_path / "mvs")
    (out / "images" / "00000001.jpg").unlink()
    with pytest.raises(WorkspaceError, match="view 1 has a cam file but no image"):
        load_mvsnet_scene(out)
