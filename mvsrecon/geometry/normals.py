"""Surface normals from a depth map (torch, pure).

Conventions: ``K`` (3,3) with the top-left pixel centre at (0,0); depth is z-depth, 0 = none.
Normals are unit vectors in the camera frame (x right, y down, z forward) that point toward
the camera (``n . X < 0`` for the surface point ``X``), as COLMAP's normal maps do.
"""
from __future__ import annotations

import torch

from .camera import backproject


def camera_points(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Back-project a depth map: depth (H,W), K (3,3) -> (H,W,3) camera-frame points."""
    H, W = depth.shape
    y, x = torch.meshgrid(torch.arange(H, dtype=depth.dtype, device=depth.device),
                          torch.arange(W, dtype=depth.dtype, device=depth.device), indexing="ij")
    return backproject(x, y, depth, K)  # H,W,3


def _one_sided_difference(P: torch.Tensor, valid: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Difference of neighbouring points along ``dim`` (0 = rows, 1 = columns).

    P (H,W,3), valid (H,W) -> (diff (H,W,3), ok (H,W)). Of the forward and backward
    differences it takes the one with the smaller depth change (so a depth edge on one side
    does not tilt the normal); ``ok`` is False where neither neighbour is valid.
    """
    n = P.shape[dim]
    fwd = torch.zeros_like(P)
    bwd = torch.zeros_like(P)
    okf = torch.zeros_like(valid)
    okb = torch.zeros_like(valid)
    if n > 1:
        d = P.narrow(dim, 1, n - 1) - P.narrow(dim, 0, n - 1)  # (n-1 along dim),3
        ok = valid.narrow(dim, 1, n - 1) & valid.narrow(dim, 0, n - 1)
        fwd.narrow(dim, 0, n - 1).copy_(d)
        okf.narrow(dim, 0, n - 1).copy_(ok)
        bwd.narrow(dim, 1, n - 1).copy_(d)
        okb.narrow(dim, 1, n - 1).copy_(ok)
    inf = torch.tensor(float("inf"), dtype=P.dtype, device=P.device)
    jf = torch.where(okf, fwd[..., 2].abs(), inf)
    jb = torch.where(okb, bwd[..., 2].abs(), inf)
    use_fwd = jf <= jb
    diff = torch.where(use_fwd.unsqueeze(-1), fwd, bwd)  # H,W,3
    return diff, okf | okb


def normals_from_depth(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Unit camera-frame normals of a depth map, pointing toward the camera.

    depth (H,W) z-depth (0 = invalid), K (3,3) -> (H,W,3); (0,0,0) where the depth or both
    neighbours in x or in y are invalid. Never NaN.
    """
    valid = (depth > 0) & torch.isfinite(depth)
    P = camera_points(torch.where(valid, depth, torch.zeros_like(depth)), K)  # H,W,3
    dx, okx = _one_sided_difference(P, valid, dim=1)  # H,W,3
    dy, oky = _one_sided_difference(P, valid, dim=0)  # H,W,3
    n = torch.linalg.cross(dy, dx, dim=-1)  # H,W,3 (toward the camera on a fronto-parallel plane)
    norm = n.norm(dim=-1, keepdim=True)  # H,W,1
    ok = valid & okx & oky & (norm[..., 0] > 0)
    n = n / norm.clamp(min=1e-20)
    flip = (n * P).sum(-1, keepdim=True) > 0  # H,W,1: pointing away from the camera
    n = torch.where(flip, -n, n)
    return torch.where(ok.unsqueeze(-1), n, torch.zeros_like(n))
