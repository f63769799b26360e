"""Multi-view geometric consistency of depth maps (torch, batched over source views).

The round trip behind every depth-map fusion: a reference pixel ``p`` with depth ``d`` is lifted
to 3D, projected into a source view at ``q``; the source's depth is read at ``q`` (bilinear in
*inverse* depth, which is exact on planes), lifted back to 3D and projected into the reference.
The source *agrees* when that point lands close to ``p`` (reprojection error, pixels) at nearly
the same depth (relative depth difference).

Conventions: ``K`` (3,3) or (S,3,3) with the top-left pixel centre at (0,0); ``T`` (4,4) or
(S,4,4) world-to-camera; pixels are (x, y) = (column, row); depth is z-depth, 0 = invalid.
Every function is pure: tensors in, tensors out, nothing read from disk.
"""
from __future__ import annotations

from typing import NamedTuple

import torch


class Reprojection(NamedTuple):
    """The round trip of N reference pixels through S source views."""

    src_xy: torch.Tensor
    """(S,2,N) where each reference point lands in each source (pixels)."""
    src_points: torch.Tensor
    """(S,3,N) the sources' 3D points (lifted from ``src_xy`` with the sampled source depth),
    in the *reference camera* frame."""
    reproj_error: torch.Tensor
    """(S,N) distance in pixels between the reference pixel and ``src_points`` projected into it."""
    depth_diff: torch.Tensor
    """(S,N) relative depth difference ``|z(src_points) - d_ref| / d_ref``."""
    valid: torch.Tensor
    """(S,N) bool: the point is in front of the source, lands inside it on a valid depth, and the
    source's point is in front of the reference. Errors where ``valid`` is false are +inf."""


def _corners(xy: torch.Tensor, height: int, width: int):
    """The 4 bilinear corners of sample positions xy (S,2,N).

    Returns (flat index (4,S,N) into an H*W image, clamped; weights (4,S,N); inside (4,S,N)).
    A corner outside the image with a zero weight counts as inside (it does not contribute).
    """
    x, y = xy[:, 0], xy[:, 1]  # S,N
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = x - x0, y - y0
    xs = torch.stack([x0, x0 + 1, x0, x0 + 1])  # 4,S,N
    ys = torch.stack([y0, y0, y0 + 1, y0 + 1])  # 4,S,N
    w = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy])  # 4,S,N
    inside = (xs >= 0) & (xs <= width - 1) & (ys >= 0) & (ys <= height - 1)
    inside = inside | (w == 0)
    xi = xs.clamp(0, width - 1).long()
    yi = ys.clamp(0, height - 1).long()
    return yi * width + xi, w, inside


def sample_bilinear(maps: torch.Tensor, xy: torch.Tensor,
                    valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear samples of S maps at S sets of points.

    maps (S,C,H,W), xy (S,2,N) pixel positions, valid (S,H,W) bool or None ->
    (values (S,C,N), ok (S,N) bool); integer maps (images) give values of xy's float dtype.
    ``ok`` is false where a corner with a non-zero weight is
    outside the image or not ``valid``; values there are meaningless (set to 0).
    """
    S, C, H, W = maps.shape
    N = xy.shape[-1]
    idx, w, inside = _corners(xy, H, W)  # 4,S,N
    flat = maps.reshape(S, C, H * W)  # S,C,HW
    dtype = maps.dtype if maps.is_floating_point() else xy.dtype
    out = torch.zeros(S, C, N, dtype=dtype, device=maps.device)
    ok = inside.all(dim=0)  # S,N
    for c in range(4):
        out += w[c].unsqueeze(1).to(dtype) * torch.gather(
            flat, 2, idx[c].unsqueeze(1).expand(S, C, N)).to(dtype)  # S,C,N
        if valid is not None:
            corner_valid = torch.gather(valid.reshape(S, H * W), 1, idx[c])  # S,N
            ok &= corner_valid | (w[c] == 0)
    out = torch.where(ok.unsqueeze(1), out, torch.zeros_like(out))
    return out, ok


def sample_depth(depth: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Depth of S depth maps at S sets of points, interpolated bilinearly in inverse depth.

    depth (S,H,W) z-depth (0 = invalid), xy (S,2,N) -> (S,N) z-depth, 0 where any contributing
    corner is invalid or outside the image. Inverse depth is affine in pixel coordinates on a
    plane, so the samples of an exact depth map of a plane are exact.
    """
    valid = depth > 0
    inv = torch.where(valid, 1.0 / depth.clamp(min=torch.finfo(depth.dtype).tiny), torch.zeros_like(depth))
    inv_s, ok = sample_bilinear(inv.unsqueeze(1), xy, valid)  # S,1,N ; S,N
    inv_s = inv_s[:, 0]  # S,N
    ok &= inv_s > 0
    return torch.where(ok, 1.0 / inv_s.clamp(min=torch.finfo(depth.dtype).tiny), torch.zeros_like(inv_s))


def _apply(R: torch.Tensor, t: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """R (S,3,3), t (S,3), X (S,3,N) or (3,N) -> (S,3,N) = R X + t."""
    return R @ X + t.unsqueeze(-1)


def reproject(depth_ref: torch.Tensor, pix_ref: torch.Tensor, K_ref: torch.Tensor, T_ref: torch.Tensor,
              src_depth: torch.Tensor, K_src: torch.Tensor, T_src: torch.Tensor) -> Reprojection:
    """Round trip of reference pixels through every source view.

    depth_ref (N,) z-depths (> 0) of the reference pixels pix_ref (2,N); K_ref (3,3), T_ref (4,4);
    src_depth (S,H,W) source depth maps (0 = invalid; different sizes: pad with zeros);
    K_src (S,3,3), T_src (S,4,4). Returns a :class:`Reprojection`.
    """
    S = src_depth.shape[0]
    dtype, device = depth_ref.dtype, depth_ref.device
    K_ref, T_ref = K_ref.to(dtype), T_ref.to(dtype)
    K_src, T_src = K_src.to(dtype), T_src.to(dtype)
    ones = torch.ones_like(depth_ref)
    pix_h = torch.stack([pix_ref[0], pix_ref[1], ones])  # 3,N
    X_ref = (torch.linalg.inv(K_ref) @ pix_h) * depth_ref  # 3,N   reference camera frame
    rel = T_src @ torch.linalg.inv(T_ref)  # S,4,4  reference camera -> source camera
    R, t = rel[:, :3, :3], rel[:, :3, 3]  # S,3,3 ; S,3
    X_src = _apply(R, t, X_ref)  # S,3,N
    z_src = X_src[:, 2]  # S,N
    p = K_src @ X_src  # S,3,N
    src_xy = p[:, :2] / z_src.clamp(min=1e-12).unsqueeze(1)  # S,2,N
    d_src = sample_depth(src_depth, src_xy)  # S,N
    src_h = torch.cat([src_xy, torch.ones_like(z_src).unsqueeze(1)], dim=1)  # S,3,N
    Xs_src = (torch.linalg.inv(K_src) @ src_h) * d_src.unsqueeze(1)  # S,3,N   source camera frame
    Xs_ref = R.transpose(1, 2) @ (Xs_src - t.unsqueeze(-1))  # S,3,N   reference camera frame
    z_back = Xs_ref[:, 2]  # S,N
    q = K_ref.expand(S, 3, 3) @ Xs_ref  # S,3,N
    back_xy = q[:, :2] / z_back.clamp(min=1e-12).unsqueeze(1)  # S,2,N
    valid = (z_src > 0) & (d_src > 0) & (z_back > 0)  # S,N
    inf = torch.full_like(z_back, float("inf"))
    err = torch.where(valid, (back_xy - pix_ref.to(dtype).unsqueeze(0)).norm(dim=1), inf)  # S,N
    ddiff = torch.where(valid, (z_back - depth_ref).abs() / depth_ref, inf)  # S,N
    return Reprojection(src_xy=src_xy, src_points=Xs_ref, reproj_error=err, depth_diff=ddiff,
                        valid=valid)


def dynamic_agreement(rep: Reprojection, *, pix_base: float = 4.0, depth_base: float = 1300.0,
                      min_level: int = 2, max_level: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Dynamic consistency check (Yan et al. 2020, D2HC-RMVSNet; as MVSFormer uses it).

    A source agrees at level n when ``reproj_error < n / pix_base`` and
    ``depth_diff < n / depth_base``; a pixel passes when, for some n in
    ``min_level .. max_level`` (default: the number of sources S), at least n sources agree at
    level n. rep with (S,N) errors -> (keep (N,) bool, agree (S,N) bool), where ``agree`` is the
    agreement at the loosest level (the sources a fused point averages, as the official code does).
    """
    S = rep.reproj_error.shape[0]
    top = S if max_level is None else min(int(max_level), S)
    N = rep.reproj_error.shape[1]
    keep = torch.zeros(N, dtype=torch.bool, device=rep.reproj_error.device)
    agree = torch.zeros_like(rep.valid)
    if top < min_level:
        return keep, agree
    for n in range(min_level, top + 1):
        agree = (rep.reproj_error < n / pix_base) & (rep.depth_diff < n / depth_base)  # S,N
        keep |= agree.sum(dim=0) >= n
    return keep, agree


def static_agreement(rep: Reprojection, *, max_reproj: float = 1.0, max_depth_diff: float = 0.01,
                     min_views: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """Static consistency check (the Gipuma / MVSNet filter): a source agrees when
    ``reproj_error < max_reproj`` and ``depth_diff < max_depth_diff``; a pixel passes when at least
    ``min_views`` sources agree. rep with (S,N) errors -> (keep (N,) bool, agree (S,N) bool)."""
    agree = (rep.reproj_error < max_reproj) & (rep.depth_diff < max_depth_diff)  # S,N
    return agree.sum(dim=0) >= min_views, agree
