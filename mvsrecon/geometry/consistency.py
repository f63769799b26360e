"""Multi-view geometric consistency of depth maps (torch, batched over source views).

The round trip behind every depth-map fusion: a reference pixel ``p`` with depth ``d`` is lifted
to 3D, projected into a source view at ``q``; the source's depth is read at ``q`` (bilinear in
*inverse* depth, which is exact on planes, over the neighbours that agree with the nearest
pixel, so that depth edges and outlier pixels do not mix in), lifted back to 3D and projected
into the reference.
The source *agrees* when that point lands close to ``p`` (reprojection error, pixels) at nearly
the same depth (relative depth difference).

Conventions: ``K`` (3,3) or (S,3,3) with the top-left pixel centre at (0,0); ``T`` (4,4) or
(S,4,4) world-to-camera; pixels are (x, y) = (column, row); depth is z-depth, 0 = invalid.
Every function is pure: tensors in, tensors out, nothing read from disk.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F


MAX_SPREAD = 0.05
"""Default relative spread of inverse depth within which the four pixels around a read position
count as one surface (:func:`sample_depth`): wide enough for steeply slanted surfaces, whose depth
changes by a few percent from pixel to pixel, narrow enough to keep a 5 % jump (a surface in
front of another) apart."""


class Reprojection(NamedTuple):
    """The round trip of N reference pixels through S source views."""

    src_xy: torch.Tensor
    """(S,2,N) where each reference point lands in each source (pixels)."""
    src_at: torch.Tensor
    """(S,2,N) the source position whose depth was read: ``src_xy``, or the nearest pixel centre
    where the depth could not be interpolated (see :func:`sample_depth`)."""
    src_points: torch.Tensor
    """(S,3,N) the sources' 3D points (lifted from ``src_at`` with the sampled source depth),
    in the *reference camera* frame."""
    reproj_error: torch.Tensor
    """(S,N) distance in pixels between the reference pixel and ``src_points`` projected into it."""
    depth_diff: torch.Tensor
    """(S,N) relative depth difference ``|z(src_points) - d_ref| / d_ref``."""
    valid: torch.Tensor
    """(S,N) bool: the point is in front of the source, lands inside it on a valid depth, and the
    source's point is in front of the reference. Errors where ``valid`` is false are +inf."""


def _grid(xy: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel positions xy (S,2,N) -> grid_sample grid (S,1,N,2) (align_corners=True: pixel centres at +-1)."""
    gx = xy[:, 0] * (2.0 / max(width - 1, 1)) - 1.0  # S,N
    gy = xy[:, 1] * (2.0 / max(height - 1, 1)) - 1.0  # S,N
    return torch.stack([gx, gy], dim=-1).unsqueeze(1)  # S,1,N,2


def smooth_blocks(inv: torch.Tensor, max_spread: float) -> torch.Tensor:
    """inv (S,H,W) inverse depth (0 = invalid) -> (S,H-1,W-1) bool: the 2x2 block with top-left
    pixel (y, x) is valid and its inverse depths agree within ``max_spread`` (relative)."""
    a, b, c, d = inv[:, :-1, :-1], inv[:, :-1, 1:], inv[:, 1:, :-1], inv[:, 1:, 1:]
    hi = torch.maximum(torch.maximum(a, b), torch.maximum(c, d))
    lo = torch.minimum(torch.minimum(a, b), torch.minimum(c, d))
    return (lo > 0) & (hi <= lo * (1.0 + max_spread))


class DepthLookup(NamedTuple):
    """What :func:`sample_depth` derives from S depth maps, computed once per map and reused for
    every reference that reads them."""

    inv: torch.Tensor
    """(S,H,W) inverse depth, 0 where the depth is invalid."""
    smooth: torch.Tensor
    """(S,H-1,W-1) bool, :func:`smooth_blocks` of ``inv``."""


def depth_lookup(depth: torch.Tensor, max_spread: float = MAX_SPREAD) -> DepthLookup:
    """depth (S,H,W) z-depth (0 = invalid) -> its :class:`DepthLookup`."""
    tiny = torch.finfo(depth.dtype).tiny
    inv = torch.where(depth > 0, 1.0 / depth.clamp(min=tiny), torch.zeros_like(depth))  # S,H,W
    H, W = depth.shape[-2:]
    if H > 1 and W > 1:
        smooth = smooth_blocks(inv, max_spread)  # S,H-1,W-1
    else:
        smooth = torch.zeros(depth.shape[0], max(H - 1, 0), max(W - 1, 0), dtype=torch.bool, device=depth.device)
    return DepthLookup(inv, smooth)


def sample_depth(depth: torch.Tensor, xy: torch.Tensor, *, max_spread: float = MAX_SPREAD,
                 lookup: DepthLookup | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth of S depth maps at S sets of points, robust to depth edges and outliers.

    depth (S,H,W) z-depth (0 = invalid), xy (S,2,N) -> (z-depth (S,N), 0 where none can be read;
    position (S,2,N) the depth belongs to). The inverse depth is the weighted mean, with bilinear
    weights, over those of the four surrounding pixels that are valid and agree within
    ``max_spread`` (relative) with the nearest one, and the position the same weighted mean of
    their pixel centres: plain bilinear interpolation at ``xy`` when all four agree, and never a
    mix of two surfaces across a depth edge, nor of a surface with an outlier pixel. Inverse
    depth is affine in pixel coordinates on a plane, so the samples of an exact depth map of a
    plane are exact points of the plane. Depth is 0 where the nearest pixel is outside the image
    or invalid. ``lookup``: ``depth_lookup(depth, max_spread)`` computed beforehand (the same
    maps read by many references), or None to compute it here.
    """
    S, H, W = depth.shape
    N = xy.shape[-1]
    tiny = torch.finfo(depth.dtype).tiny
    inv, smooth = lookup if lookup is not None else depth_lookup(depth, max_spread)  # S,H,W ; S,H-1,W-1
    x, y = xy[:, 0].to(depth.dtype), xy[:, 1].to(depth.dtype)  # S,N
    out = torch.zeros(S, N, dtype=depth.dtype, device=depth.device)
    at = xy.to(depth.dtype).clone(memory_format=torch.contiguous_format)  # S,2,N
    # common case, in one pass: inside the pixel-centre rectangle, four valid corners that agree
    fast = (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)  # S,N
    if H > 1 and W > 1:
        x0 = torch.floor(x).clamp(0, W - 2).long()
        y0 = torch.floor(y).clamp(0, H - 2).long()
        fast &= torch.gather(smooth.reshape(S, -1), 1, y0 * (W - 1) + x0)
        inv_b = F.grid_sample(inv.unsqueeze(1), _grid(at, H, W), mode="bilinear", padding_mode="zeros",
                              align_corners=True)[:, 0, 0]  # S,N
        out = torch.where(fast, inv_b, out)
    else:
        fast &= False
    # the rest, one by one corner: edges, holes, outliers, image borders
    near_inside = (x > -0.5) & (x < W - 0.5) & (y > -0.5) & (y < H - 0.5)  # the nearest pixel exists
    s_idx, n_idx = torch.nonzero(near_inside & ~fast, as_tuple=True)  # M ; M
    if s_idx.numel():
        lin = s_idx * N + n_idx  # M   flat (source, point) pairs
        xs, ys = x.reshape(-1).index_select(0, lin), y.reshape(-1).index_select(0, lin)  # M
        x0, y0 = torch.floor(xs), torch.floor(ys)  # M
        fx, fy = xs - x0, ys - y0  # M
        cx = torch.stack([x0, x0 + 1, x0, x0 + 1])  # 4,M   corners (0,0) (1,0) (0,1) (1,1)
        cy = torch.stack([y0, y0, y0 + 1, y0 + 1])  # 4,M
        w = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy])  # 4,M   bilinear
        inside = (cx >= 0) & (cx <= W - 1) & (cy >= 0) & (cy <= H - 1)  # 4,M
        idx = s_idx * (H * W) + cy.clamp(0, H - 1).long() * W + cx.clamp(0, W - 1).long()  # 4,M
        v = torch.where(inside, inv.reshape(-1).index_select(0, idx.reshape(-1)).reshape(4, -1),
                        torch.zeros_like(w))  # 4,M
        # the nearest pixel is one of the four corners (round(x) is x0 or x0 + 1)
        k = (torch.round(xs) - x0).long() + 2 * (torch.round(ys) - y0).long()  # M
        anchor = v.gather(0, k.unsqueeze(0))[0]  # M
        wu = torch.where((v > 0) & ((v - anchor).abs() <= max_spread * anchor), w, torch.zeros_like(w))  # 4,M
        total = wu.sum(dim=0)  # M
        ok = (anchor > 0) & (total > 0)  # M
        t = total.clamp(min=tiny)  # M
        out.view(-1).index_copy_(0, lin, torch.where(ok, (wu * v).sum(dim=0) / t, torch.zeros_like(t)))
        # the weighted mean of the corners used; on a plane the mean inverse depth belongs exactly
        # to the mean position (inverse depth is affine there)
        at_x = s_idx * (2 * N) + n_idx  # M   flat index of (s, 0, n) in at (S,2,N)
        at.view(-1).index_copy_(0, at_x, torch.where(ok, (wu * cx).sum(dim=0) / t, xs))
        at.view(-1).index_copy_(0, at_x + N, torch.where(ok, (wu * cy).sum(dim=0) / t, ys))
    return torch.where(out > 0, 1.0 / out.clamp(min=tiny), torch.zeros_like(out)), at


def round_trip_maps(K_ref: torch.Tensor, T_ref: torch.Tensor, K_src: torch.Tensor,
                    T_src: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The affine maps of the round trip between a reference and S sources, each composed into one.

    K_ref (3,3), T_ref (4,4) world-to-camera, K_src (S,3,3), T_src (S,4,4) -> fwd (S,3,3),
    fwd_t (S,3): a reference pixel times its depth, (x d, y d, d), to the source's homogeneous
    pixel ``fwd @ h + fwd_t``; back (S,3,3), back_t (S,3): a source pixel times its depth to the
    reference's; K_ref_inv (3,3). (Used by :func:`reproject` and, in float64, by the CPU fusion
    kernels.)
    """
    rel = T_src @ torch.linalg.inv(T_ref)  # S,4,4   reference camera -> source camera
    R, t = rel[:, :3, :3], rel[:, :3, 3:]  # S,3,3 ; S,3,1
    Rt = R.transpose(1, 2)  # S,3,3
    K_ref_inv, K_src_inv = torch.linalg.inv(K_ref), torch.linalg.inv(K_src)  # 3,3 ; S,3,3
    fwd = K_src @ R @ K_ref_inv  # S,3,3
    back = K_ref @ Rt @ K_src_inv  # S,3,3
    return fwd, (K_src @ t)[..., 0], back, -(K_ref @ Rt @ t)[..., 0], K_ref_inv


def reproject(depth_ref: torch.Tensor, pix_ref: torch.Tensor, K_ref: torch.Tensor, T_ref: torch.Tensor,
              src_depth: torch.Tensor, K_src: torch.Tensor, T_src: torch.Tensor, *,
              src_lookup: DepthLookup | None = None, max_spread: float = MAX_SPREAD) -> Reprojection:
    """Round trip of reference pixels through every source view.

    depth_ref (N,) z-depths (> 0) of the reference pixels pix_ref (2,N); K_ref (3,3), T_ref (4,4);
    src_depth (S,H,W) source depth maps (0 = invalid; different sizes: pad with zeros);
    K_src (S,3,3), T_src (S,4,4); ``src_lookup``: ``depth_lookup(src_depth)`` when already
    computed with the same ``max_spread`` (see :func:`sample_depth`). Returns a :class:`Reprojection`.
    """
    dtype = depth_ref.dtype
    fwd, fwd_t, back, back_t, K_ref_inv = round_trip_maps(K_ref.to(dtype), T_ref.to(dtype), K_src.to(dtype),
                                                          T_src.to(dtype))
    fwd_t, back_t = fwd_t.unsqueeze(-1), back_t.unsqueeze(-1)  # S,3,1
    ref_h = torch.stack([pix_ref[0] * depth_ref, pix_ref[1] * depth_ref, depth_ref])  # 3,N
    p = fwd @ ref_h + fwd_t  # S,3,N
    z_src = p[:, 2]  # S,N   depth in the source
    src_xy = p[:, :2] / z_src.clamp(min=1e-12).unsqueeze(1)  # S,2,N
    d_src, at = sample_depth(src_depth, src_xy, max_spread=max_spread, lookup=src_lookup)  # S,N ; S,2,N
    src_h = torch.cat([at * d_src.unsqueeze(1), d_src.unsqueeze(1)], dim=1)  # S,3,N
    q = back @ src_h + back_t  # S,3,N   the source's point as a homogeneous reference pixel
    z_back = q[:, 2]  # S,N
    back_xy = q[:, :2] / z_back.clamp(min=1e-12).unsqueeze(1)  # S,2,N
    Xs_ref = K_ref_inv @ q  # S,3,N   reference camera frame
    valid = (z_src > 0) & (d_src > 0) & (z_back > 0)  # S,N
    inf = torch.full_like(z_back, float("inf"))
    delta = back_xy - pix_ref.to(dtype).unsqueeze(0)  # S,2,N
    err = torch.where(valid, torch.sqrt(delta[:, 0] ** 2 + delta[:, 1] ** 2), inf)  # S,N
    ddiff = torch.where(valid, (z_back - depth_ref).abs() / depth_ref, inf)  # S,N
    return Reprojection(src_xy=src_xy, src_at=at, src_points=Xs_ref, reproj_error=err, depth_diff=ddiff,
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
    S, N = rep.reproj_error.shape
    top = S if max_level is None else min(int(max_level), S)
    if top < min_level:
        return (torch.zeros(N, dtype=torch.bool, device=rep.valid.device), torch.zeros_like(rep.valid))
    # a source agrees at level n iff n > level, its smallest (real-valued) passing level
    level = torch.maximum(rep.reproj_error * pix_base, rep.depth_diff * depth_base)  # S,N
    ranked = torch.sort(level, dim=0).values[min_level - 1:top]  # L,N   the n-th best source at row n - min_level
    n = torch.arange(min_level, top + 1, dtype=level.dtype, device=level.device).unsqueeze(1)  # L,1
    keep = (ranked < n).any(dim=0)  # N   at least n sources agree at some level n
    return keep, level < top


def static_agreement(rep: Reprojection, *, max_reproj: float = 1.0, max_depth_diff: float = 0.01,
                     min_views: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """Static consistency check (the Gipuma / MVSNet filter): a source agrees when
    ``reproj_error < max_reproj`` and ``depth_diff < max_depth_diff``; a pixel passes when at least
    ``min_views`` sources agree. rep with (S,N) errors -> (keep (N,) bool, agree (S,N) bool)."""
    agree = (rep.reproj_error < max_reproj) & (rep.depth_diff < max_depth_diff)  # S,N
    return agree.sum(dim=0) >= min_views, agree
