"""Umeyama similarity alignment on hand-built point sets."""
import numpy as np
import pytest

from mvsrecon.errors import InputError
from mvsrecon.geometry.align import align_cameras, apply_similarity, umeyama


def test_recovers_a_known_similarity():
    # 90 degrees about z, scale 2, shift (1, 2, 3): (1,0,0) -> 2*(0,1,0) + t = (1, 4, 3)
    R = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    src = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]])
    dst = 2 * src @ R.T + np.array([1.0, 2, 3])
    assert np.allclose(dst[0], [1, 4, 3])
    s, R_est, t = umeyama(src, dst)
    assert np.isclose(s, 2) and np.allclose(R_est, R) and np.allclose(t, [1, 2, 3])
    assert np.allclose(apply_similarity(src, s, R_est, t), dst)


def test_reflection_is_never_returned():
    src = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]])
    dst = src * np.array([1, 1, -1])  # a mirror image
    _, R, _ = umeyama(src, dst)
    assert np.isclose(np.linalg.det(R), 1)


def test_align_cameras_by_name():
    a = {"x": np.zeros(3), "y": np.array([1.0, 0, 0]), "z": np.array([0, 1.0, 0]), "w": np.array([0, 0, 2.0]),
         "only_a": np.ones(3)}
    R0 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    b = {k: 3 * R0 @ a[k] + 1.0 for k in ("w", "z", "y", "x")}  # another order: matched by name, not position
    s, R, t, names = align_cameras(a, b)
    assert names == ["w", "x", "y", "z"] and np.isclose(s, 3) and np.allclose(R, R0) and np.allclose(t, 1.0)
    with pytest.raises(InputError, match="at least 3"):
        align_cameras({"x": np.zeros(3)}, b)
