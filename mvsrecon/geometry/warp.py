"""Warping source images into a reference view through depth hypotheses (torch, pure).

Conventions: ``K`` (3,3) intrinsics with the top-left pixel centre at (0,0); ``T_rel``
(4,4) maps reference-camera points to source-camera points (``T_src @ T_ref^-1``); pixel
coordinates are (x, y) = (column, row).

A reference pixel ``u = (x, y, 1)`` at z-depth ``d`` (inverse depth ``q = 1/d``) lands in the
source at the homogeneous point ``K_s (R d K_r^-1 u + t)``; dividing by ``d`` gives
``a(u) + q b`` with ``a = K_s R K_r^-1 u`` and ``b = K_s t``. :func:`source_rays` computes
``a`` and ``b`` once per source, after which any set of (per-pixel) inverse depths projects
with a multiply-add (:func:`project_inverse_depths`).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def resize_intrinsics(K: torch.Tensor, src_size: tuple[int, int], dst_size: tuple[int, int]) -> torch.Tensor:
    """Intrinsics of an image resized from ``src_size`` to ``dst_size`` (both (W,H)).

    K (...,3,3) -> (...,3,3). With the top-left pixel centre at (0,0), a pixel centre ``x``
    moves to ``(x + 0.5) * sx - 0.5`` where ``sx = W_dst / W_src`` (and likewise in y), which is
    the sampling of ``F.interpolate(..., align_corners=False)`` and of area averaging.
    """
    sx = dst_size[0] / src_size[0]
    sy = dst_size[1] / src_size[1]
    S = torch.tensor([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]],
                     dtype=K.dtype, device=K.device)
    return S @ K


def source_rays(K_ref: torch.Tensor, K_src: torch.Tensor, T_rel: torch.Tensor,
                height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The two terms of the reference-to-source projection at inverse depth ``q``.

    K_ref (3,3), K_src (3,3), T_rel (4,4), reference size -> ``a`` (3,H,W) = K_s R K_r^-1 u
    and ``b`` (3,) = K_s t; the source point of pixel u at inverse depth q is ``a(u) + q b``
    (homogeneous, scaled by q; its third coordinate is the source z-depth times q).
    """
    R, t = T_rel[:3, :3], T_rel[:3, 3]
    y, x = torch.meshgrid(torch.arange(height, dtype=K_ref.dtype, device=K_ref.device),
                          torch.arange(width, dtype=K_ref.dtype, device=K_ref.device), indexing="ij")
    pix = torch.stack([x, y, torch.ones_like(x)]).reshape(3, -1)  # 3,HW
    a = (K_src @ R @ torch.linalg.inv(K_ref)) @ pix  # 3,HW
    return a.reshape(3, height, width), K_src @ t  # (3,H,W), (3,)


def project_inverse_depths(a: torch.Tensor, b: torch.Tensor, q: torch.Tensor,
                           eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """Project reference pixels at inverse depths ``q`` into the source.

    a (3,H,W), b (3,) from :func:`source_rays`; q (D,H,W) or (D,1,1) inverse depths (> 0)
    -> (xy (D,H,W,2) source pixel coordinates, in_front (D,H,W) bool: the point is in front of
    the source camera). Points behind it get the coordinates of a point just in front.
    """
    w = a[2] + b[2] * q  # D,H,W
    in_front = w > eps
    inv_w = 1.0 / w.clamp(min=eps)  # D,H,W
    x = (a[0] + b[0] * q) * inv_w  # D,H,W
    y = (a[1] + b[1] * q) * inv_w  # D,H,W
    return torch.stack([x, y], dim=-1), in_front  # (D,H,W,2), (D,H,W)


def grid_rays(a: torch.Tensor, b: torch.Tensor, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Rewrite :func:`source_rays` terms so that projecting with them yields ``grid_sample``
    coordinates in a ``width`` x ``height`` source directly (saves a pass per hypothesis).

    a (3,H,W), b (3,) -> (a', b') of the same shapes: :func:`project_inverse_depths` with them
    gives the ``grid_sample(align_corners=True)`` coordinates of the pixel coordinates
    (``x_grid = x * 2/(W-1) - 1``, and as a fraction of the third row: ``(c a_x - a_z) / a_z``).
    """
    cx = 2.0 / max(width - 1, 1)
    cy = 2.0 / max(height - 1, 1)
    a2 = torch.stack([a[0] * cx - a[2], a[1] * cy - a[2], a[2]])  # 3,H,W
    b2 = torch.stack([b[0] * cx - b[2], b[1] * cy - b[2], b[2]])  # 3
    return a2, b2


def inside_grid(grid: torch.Tensor) -> torch.Tensor:
    """(...,2) ``grid_sample`` coordinates -> (...) bool: inside the image (both within [-1,1])."""
    return (grid.abs() <= 1.0).all(dim=-1)


def sample_grid(image: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinearly sample ``image`` (C,Hs,Ws) at ``grid`` (D,H,W,2) (``align_corners=True``
    coordinates) -> (D,C,H,W); outside the image the border repeats."""
    C = image.shape[0]
    D, H, W, _ = grid.shape
    out = F.grid_sample(image.unsqueeze(0), grid.reshape(1, D * H, W, 2), mode="bilinear",
                        padding_mode="border", align_corners=True)  # 1,C,DH,W
    return out.reshape(C, D, H, W).transpose(0, 1)  # D,C,H,W


def inside_image(xy: torch.Tensor, width: int, height: int, margin: float = 0.0) -> torch.Tensor:
    """(...,2) pixel coordinates -> (...) bool: within ``[margin, W-1-margin] x [margin, H-1-margin]``."""
    x, y = xy[..., 0], xy[..., 1]
    return (x >= margin) & (x <= width - 1 - margin) & (y >= margin) & (y <= height - 1 - margin)
