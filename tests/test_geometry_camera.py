"""Projection helpers against hand-computed values."""
import math

import torch

from mvsrecon.geometry.camera import backproject, pixel_grid, project, relative_pose, transform

K = torch.tensor([[[100.0, 0.0, 50.0], [0.0, 200.0, 20.0], [0.0, 0.0, 1.0]]])


def test_pixel_grid_order():
    g = pixel_grid(2, 3)
    assert g.shape == (3, 6)
    assert g[:, 4].tolist() == [1.0, 1.0, 1.0]  # row 1, column 1


def test_backproject_then_project_is_identity():
    depth = torch.full((1, 2, 3), 4.0)
    pts = backproject(depth, K)
    # pixel (x=2, y=1) at depth 4: X = (2-50)/100*4, Y = (1-20)/200*4
    assert torch.allclose(pts[0, :, 5], torch.tensor([-1.92, -0.38, 4.0]))
    xy, z = project(pts, K)
    assert torch.allclose(xy, pixel_grid(2, 3)[:2].unsqueeze(0), atol=1e-5)
    assert torch.allclose(z, torch.full((1, 6), 4.0))


def test_transform_and_relative_pose():
    c, s = math.cos(math.pi / 2), math.sin(math.pi / 2)
    T = torch.tensor([[[c, -s, 0, 1.0], [s, c, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]]])
    p = torch.tensor([[[1.0], [0.0], [0.0]]])
    assert torch.allclose(transform(T, p)[0, :, 0], torch.tensor([1.0, 1.0, 2.0]), atol=1e-6)
    rel = relative_pose(T, T)
    assert torch.allclose(rel, torch.eye(4).unsqueeze(0), atol=1e-6)
