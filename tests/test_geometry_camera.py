"""Back-projection against hand values and against projection with a rotated, moved camera."""
import math

import torch

from mvsrecon.geometry.camera import backproject

K = torch.tensor([[100.0, 0.0, 50.0], [0.0, 200.0, 20.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def test_camera_frame_by_hand():
    # pixel (x=2, y=1) at depth 4: X = (2-50)/100*4, Y = (1-20)/200*4
    X = backproject(torch.tensor([2.0]), torch.tensor([1.0]), torch.tensor([4.0]), K)
    assert X.dtype == torch.float32 and torch.allclose(X[0], torch.tensor([-1.92, -0.38, 4.0]))


def test_world_points_project_back_to_their_pixels():
    c, s = math.cos(0.4), math.sin(0.4)
    T = torch.tensor([[c, -s, 0, 1.0], [s, c, 0, -0.5], [0, 0, 1, 2.0], [0, 0, 0, 1]], dtype=torch.float64)
    x, y = torch.meshgrid(torch.arange(3.0, dtype=torch.float64), torch.arange(2.0, dtype=torch.float64),
                          indexing="xy")
    depth = 1.0 + x + y  # 2,3
    world = backproject(x, y, depth, K, T)  # 2,3,3
    cam = world @ T[:3, :3].T + T[:3, 3]  # back into the camera: R X + t
    assert torch.allclose(cam[..., 2], depth)
    pix = cam @ K.T
    assert torch.allclose(pix[..., 0] / pix[..., 2], x) and torch.allclose(pix[..., 1] / pix[..., 2], y)
    # the camera centre -R^T t is where depth 0 lands
    centre = backproject(x[:1, :1], y[:1, :1], torch.zeros(1, 1, dtype=torch.float64), K, T)[0, 0]
    assert torch.allclose(centre, -T[:3, :3].T @ T[:3, 3])
