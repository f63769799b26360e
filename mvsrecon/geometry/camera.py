"""Projection and back-projection with pinhole cameras (torch, batched).

Conventions: ``K`` (...,3,3) intrinsics with the top-left pixel centre at (0,0); ``T``
(...,4,4) world-to-camera; pixel grids are (x, y) = (column, row).
"""
from __future__ import annotations

import torch


def pixel_grid(height: int, width: int, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """Homogeneous pixel coordinates of an image.

    Returns (3, H*W): rows x, y, 1, with x fastest (row-major order of the image).
    """
    y, x = torch.meshgrid(torch.arange(height, dtype=dtype, device=device),
                          torch.arange(width, dtype=dtype, device=device), indexing="ij")
    return torch.stack([x.reshape(-1), y.reshape(-1), torch.ones_like(x).reshape(-1)])


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Lift a z-depth map to camera-frame points.

    depth (B,H,W), K (B,3,3) -> points (B,3,H*W) with ``X = depth * K^-1 [x y 1]^T``.
    """
    B, H, W = depth.shape
    pix = pixel_grid(H, W, dtype=depth.dtype, device=depth.device)  # 3,HW
    rays = torch.linalg.inv(K) @ pix.unsqueeze(0)  # B,3,HW
    return rays * depth.reshape(B, 1, H * W)  # B,3,HW


def transform(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply rigid transforms: T (B,4,4), points (B,3,N) -> (B,3,N) = R p + t."""
    return T[:, :3, :3] @ points + T[:, :3, 3:4]


def project(points: torch.Tensor, K: torch.Tensor, eps: float = 1e-8) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera-frame points: points (B,3,N), K (B,3,3) -> (pixels (B,2,N), z (B,N)).

    Points with ``z <= eps`` get pixel coordinates computed with ``z = eps``; callers mask
    them with ``z > 0``.
    """
    p = K @ points  # B,3,N
    z = p[:, 2]  # B,N
    xy = p[:, :2] / z.clamp(min=eps).unsqueeze(1)  # B,2,N
    return xy, points[:, 2]


def relative_pose(T_src: torch.Tensor, T_ref: torch.Tensor) -> torch.Tensor:
    """Pose of the reference camera in the source camera: T_src (B,4,4), T_ref (B,4,4) -> (B,4,4)
    ``T_src @ T_ref^-1`` mapping reference-camera points to source-camera points."""
    return T_src @ torch.linalg.inv(T_ref)
