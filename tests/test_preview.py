"""Point splatting preview: camera construction and z-buffering."""
import numpy as np

from mvsrecon.preview import look_at, render_points


def test_look_at_identity_case():
    T = look_at(np.zeros(3), np.array([0.0, 0.0, 5.0]), np.array([0.0, -1.0, 0.0]))
    assert np.allclose(T, np.eye(4))


def test_look_at_maps_target_to_optical_axis():
    eye, target = np.array([1.0, 2.0, 3.0]), np.array([-2.0, 0.5, 7.0])
    T = look_at(eye, target, np.array([0.0, -1.0, 0.0]))
    p = T[:3, :3] @ target + T[:3, 3]
    assert np.allclose(p[:2], 0) and np.isclose(p[2], np.linalg.norm(target - eye))
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))


def test_nearer_point_wins_and_colours_land():
    # two points on the viewing axis: the near red one must hide the far blue one
    xyz = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.5, 0.0, 0.5], [-0.5, 0.0, 0.5]])
    rgb = np.array([[255, 0, 0], [0, 0, 255], [0, 255, 0], [0, 255, 0]], np.uint8)
    img = render_points(xyz, rgb, width=64, height=48, direction=np.array([0.0, 0.0, 1.0]), point_size=1)
    centre = img[23:25, 31:33].reshape(-1, 3)
    assert (centre == [255, 0, 0]).all(axis=1).any()
    assert not (img.reshape(-1, 3) == [0, 0, 255]).all(axis=1).any()
    assert (img.reshape(-1, 3) == [0, 255, 0]).all(axis=1).sum() == 2
