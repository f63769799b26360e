"""Pixel -> camera -> world lifting with a pinhole camera (torch): the one back-projection.

Conventions: ``K`` (3,3) intrinsics with the top-left pixel centre at (0,0); ``T`` (4,4)
world-to-camera; pixels are (x, y) = (column, row); depth is z-depth along the optical axis.
"""
from __future__ import annotations

import torch


def backproject(x: torch.Tensor, y: torch.Tensor, depth: torch.Tensor, K: torch.Tensor,
                T: torch.Tensor | None = None) -> torch.Tensor:
    """Pixels (x, y) at z-depths ``depth`` (all of one shape (...)) -> points (...,3).

    Camera frame ``X = depth K^-1 [x y 1]^T`` (K inverted in float64, then used in depth's
    dtype); with ``T``, world frame ``R^T (X - t)``.
    """
    Ki = torch.linalg.inv(K.to(torch.float64)).to(depth.dtype)
    X = (torch.stack([x, y, torch.ones_like(x)], dim=-1).to(depth.dtype) @ Ki.T) * depth.unsqueeze(-1)  # ...,3
    if T is None:
        return X
    T = T.to(depth.dtype)
    return (X - T[:3, 3]) @ T[:3, :3]  # ...,3  (R^T applied to row vectors)
