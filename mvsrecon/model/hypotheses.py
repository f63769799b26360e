"""Depth hypotheses of the cascade, sampled uniformly in inverse depth (far -> near).

Index 0 is the largest depth at every stage. Hypotheses are not clamped to the range.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def initial_inverse_hypotheses(depth_min: torch.Tensor, depth_max: torch.Tensor, num: int,
                               height: int, width: int) -> torch.Tensor:
    """Stage-1 hypotheses: depth_min, depth_max (B,) -> (B,num,H,W), the same for every pixel.

    ``1 / (1/dmax + (1/dmin - 1/dmax) * i/(num-1))`` for i = 0..num-1.
    """
    inv_min, inv_max = 1.0 / depth_min, 1.0 / depth_max  # B ; B
    steps = torch.arange(num, device=depth_min.device, dtype=depth_min.dtype).reshape(1, -1, 1, 1)  # 1,D,1,1
    steps = steps.repeat(1, 1, height, width) / (num - 1)  # 1,D,H,W
    inv = inv_max[:, None, None, None] + (inv_min - inv_max)[:, None, None, None] * steps  # B,D,H,W
    return 1.0 / inv  # B,D,H,W


def refined_inverse_hypotheses(depth: torch.Tensor, prev_hypotheses: torch.Tensor, num: int, ratio: float,
                               height: int, width: int) -> torch.Tensor:
    """Hypotheses around the previous stage's estimate, upsampled to the new grid.

    depth (B,h,w) and prev_hypotheses (B,D',h,w) of the previous stage -> (B,num,H,W):
    with u = 1/depth and the previous inverse step ``delta = 1/hyp[:,2] - 1/hyp[:,1]``, ``num``
    values uniform in inverse depth from u - ratio*delta to u + ratio*delta, on the h x w grid,
    then resized to H x W (trilinear, align_corners=True; the depth axis keeps its size).
    """
    delta = 1.0 / prev_hypotheses[:, 2] - 1.0 / prev_hypotheses[:, 1]  # B,h,w
    inv_near = 1.0 / depth + ratio * delta  # B,h,w
    inv_far = 1.0 / depth - ratio * delta  # B,h,w
    steps = torch.arange(num, device=depth.device, dtype=depth.dtype).reshape(1, -1, 1, 1)  # 1,D,1,1
    steps = steps.repeat(1, 1, height // 2, width // 2) / (num - 1)  # 1,D,h,w
    inv = inv_far[:, None] + (inv_near - inv_far)[:, None] * steps  # B,D,h,w
    inv = F.interpolate(inv.unsqueeze(1), [num, height, width], mode="trilinear", align_corners=True)  # B,1,D,H,W
    return 1.0 / inv.squeeze(1)  # B,D,H,W
