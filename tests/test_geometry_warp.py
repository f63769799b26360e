"""Warping through depth hypotheses and normals from depth, against hand-computed numbers."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mvsrecon.geometry.normals import camera_points, normals_from_depth
from mvsrecon.geometry.warp import (grid_rays, inside_grid, inside_image, project_inverse_depths,
                                    resize_intrinsics, sample_grid, source_rays)

D64 = torch.float64


def _K(f=100.0, cx=49.5, cy=39.5):
    return torch.tensor([[f, 0, cx], [0, f, cy], [0, 0, 1.0]], dtype=D64)


def _pose(rx=0.0, ry=0.0, t=(0.0, 0.0, 0.0)):
    cx, sx, cy, sy = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry)
    Rx = torch.tensor([[1, 0, 0], [0, cx, -sx], [0, sx, cx]], dtype=D64)
    Ry = torch.tensor([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]], dtype=D64)
    T = torch.eye(4, dtype=D64)
    T[:3, :3] = Ry @ Rx
    T[:3, 3] = torch.tensor(t, dtype=D64)
    return T


def test_resize_intrinsics_by_hand():
    K = _K(100.0, 49.5, 39.5)  # a 100 x 80 image, principal point at its centre
    K2 = resize_intrinsics(K, (100, 80), (50, 40))
    # x' = (x + 0.5) / 2 - 0.5: the centre 49.5 -> 24.5, f -> 50
    assert torch.allclose(K2, _K(50.0, 24.5, 19.5))
    # pixel (0,0) of the small image covers pixels 0..1 of the big one: centre 0.5 -> 0
    Ki = torch.linalg.inv(K)
    ray = Ki @ torch.tensor([0.5, 0.5, 1.0], dtype=D64)
    p = K2 @ ray
    assert torch.allclose(p[:2] / p[2], torch.zeros(2, dtype=D64), atol=1e-12)


def test_translation_shift_by_hand():
    """Source 0.2 to the right: a pixel at depth d moves left by f * 0.2 / d."""
    K = _K()
    T_rel = _pose(t=(-0.2, 0.0, 0.0))  # source centre at x = +0.2 in the reference frame
    a, b = source_rays(K, K, T_rel, 80, 100)
    for d in (1.0, 2.0, 5.0):
        xy, front = project_inverse_depths(a, b, torch.full((1, 1, 1), 1.0 / d, dtype=D64))
        assert front.all()
        x = torch.arange(100, dtype=D64)
        assert torch.allclose(xy[0, 10, :, 0], x - 100.0 * 0.2 / d, atol=1e-9)
        assert torch.allclose(xy[0, :, 7, 1], torch.arange(80, dtype=D64), atol=1e-9)


def test_source_rays_match_per_pixel_projection():
    """A rotated and translated source with other intrinsics: a(u) + q b is K_s (R d K_r^-1 u + t) / d."""
    K_r, K_s = _K(), _K(120.0, 51.0, 38.0)
    T_rel = _pose(0.05, -0.1, (0.3, -0.05, 0.1))
    depths = torch.tensor([1.5, 3.0, 7.0], dtype=D64)
    a, b = source_rays(K_r, K_s, T_rel, 80, 100)
    xy, _ = project_inverse_depths(a, b, (1.0 / depths).reshape(3, 1, 1))  # 3,80,100,2
    for k, (x, y) in enumerate(((0, 0), (37, 12), (99, 79))):
        X = depths[k] * torch.linalg.inv(K_r) @ torch.tensor([x, y, 1.0], dtype=D64)  # reference camera frame
        p = K_s @ (T_rel[:3, :3] @ X + T_rel[:3, 3])
        assert torch.allclose(xy[k, y, x], p[:2] / p[2], atol=1e-9)


def test_grid_rays_equal_pixels_to_grid():
    K_r, K_s = _K(), _K(90.0, 30.0, 20.0)
    T_rel = _pose(0.1, 0.1, (0.2, 0.0, 0.05))
    a, b = source_rays(K_r, K_s, T_rel, 80, 100)
    q = torch.tensor([0.2, 0.5, 0.9], dtype=D64).reshape(3, 1, 1)
    xy, front = project_inverse_depths(a, b, q)
    grid, front2 = project_inverse_depths(*grid_rays(a, b, 61, 41), q)
    assert torch.equal(front, front2)
    assert torch.allclose(grid, xy * torch.tensor([2.0 / 60, 2.0 / 40], dtype=D64) - 1.0, atol=1e-9)
    assert torch.equal(inside_grid(grid), inside_image(xy, 61, 41))


def test_points_behind_the_source_are_flagged():
    K = _K()
    T_rel = _pose(0.0, math.pi, (0.0, 0.0, 0.0))  # source looks backwards
    a, b = source_rays(K, K, T_rel, 8, 10)
    _, front = project_inverse_depths(a, b, torch.full((1, 1, 1), 0.5, dtype=D64))
    assert not front.any()


def test_sample_grid_samples_a_linear_ramp_exactly():
    Hs, Ws = 30, 40
    y, x = torch.meshgrid(torch.arange(Hs, dtype=torch.float32), torch.arange(Ws, dtype=torch.float32),
                          indexing="ij")
    img = torch.stack([2.0 * x + 3.0 * y, x - y])  # 2,Hs,Ws, linear: bilinear sampling is exact
    xy = torch.tensor([[[[3.25, 4.5], [10.0, 20.75]], [[0.0, 0.0], [39.0, 29.0]]]])  # 1,2,2,2
    out = sample_grid(img, xy * torch.tensor([2.0 / (Ws - 1), 2.0 / (Hs - 1)]) - 1.0)  # 1,2,2,2
    assert out.shape == (1, 2, 2, 2)
    assert torch.allclose(out[:, 0], 2.0 * xy[..., 0] + 3.0 * xy[..., 1], atol=1e-4)
    assert torch.allclose(out[:, 1], xy[..., 0] - xy[..., 1], atol=1e-4)


# ----------------------------------------------------------------------------- normals


def _plane_depth(n: np.ndarray, d: float, K: torch.Tensor, H: int, W: int) -> torch.Tensor:
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.linalg.inv(K.numpy()) @ np.stack([x.ravel(), y.ravel(), np.ones(H * W)])
    return torch.from_numpy((d / (n @ rays)).reshape(H, W))


@pytest.mark.parametrize("tilt", [0.0, 0.5, -0.9])
def test_normals_of_a_plane(tilt):
    K = _K()
    n = np.array([0.0, math.sin(tilt), math.cos(tilt)])  # the plane n.X = 3 faces away; normals face us
    depth = _plane_depth(n, 3.0, K, 80, 100)
    N = normals_from_depth(depth, K)  # 80,100,3
    assert N.shape == (80, 100, 3)
    assert torch.allclose(N, torch.from_numpy(-n).expand(80, 100, 3), atol=1e-6)


def test_normals_at_a_depth_edge_and_invalid_pixels():
    K = _K()
    depth = torch.full((20, 30), 2.0, dtype=D64)
    depth[:, 15:] = 4.0  # a step edge: one-sided differences keep both sides fronto-parallel
    depth[5, 5] = 0.0  # a hole
    depth[0, 0] = float("nan")
    N = normals_from_depth(depth, K)
    assert torch.isfinite(N).all()
    assert torch.equal(N[5, 5], torch.zeros(3, dtype=D64))
    assert torch.equal(N[0, 0], torch.zeros(3, dtype=D64))
    want = torch.tensor([0.0, 0.0, -1.0], dtype=D64)
    for r, c in ((10, 14), (10, 15), (10, 2), (10, 28), (4, 5), (6, 5)):
        assert torch.allclose(N[r, c], want, atol=1e-9), (r, c)
    lone = torch.zeros((5, 5), dtype=D64)
    lone[2, 2] = 1.0  # no valid neighbour: no normal
    assert torch.equal(normals_from_depth(lone, K)[2, 2], torch.zeros(3, dtype=D64))


def test_normals_point_toward_the_camera():
    K = _K()
    n = np.array([0.3, -0.2, 0.9]) / np.linalg.norm([0.3, -0.2, 0.9])
    depth = _plane_depth(n, 2.0, K, 40, 50)
    N = normals_from_depth(depth, K)
    P = camera_points(depth, K)
    assert ((N * P).sum(-1) < 0).all()
    assert torch.allclose(N.norm(dim=-1), torch.ones(40, 50, dtype=D64), atol=1e-9)
