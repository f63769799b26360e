"""The torch backend of fusion (any device): :func:`~mvsrecon.geometry.consistency.reproject`
batched over a reference's sources and chunked over its pixels, the views in a ``MapCache``."""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry.consistency import DepthLookup, depth_lookup, dynamic_agreement, reproject, static_agreement
from ..scene.model import Scene
from .types import MARK_SLACK, FusedPixels, FusedPoints
from .config import FusionConfig
from .workspace import MapCache


def _stack_sources(cache: MapCache, scene: Scene, sources: list[int], conf: FusionConfig, device, dtype):
    """The sources as the consistency check reads them: depth (S,H,W) and its DepthLookup, padded
    with invalid pixels to a common size when the views differ in size; their attribute maps
    (a list of S (H_j,W_j,C), see ViewMaps.attr); K (S,3,3), T (S,4,4)."""
    maps = [cache.get(s) for s in sources]
    # the MVSNet/Gipuma filter (static) drops unconfident source depths
    parts = [m.as_source(conf.conf if conf.method == "static" else None, conf.max_spread) for m in maps]
    if all(d.shape == parts[0][0].shape for d, _ in parts):
        depth = torch.cat([d for d, _ in parts])  # S,H,W
        lookup = DepthLookup(torch.cat([lk.inv for _, lk in parts]), torch.cat([lk.smooth for _, lk in parts]))
    else:
        Hm = max(d.shape[1] for d, _ in parts)
        Wm = max(d.shape[2] for d, _ in parts)
        pad = lambda t: F.pad(t, (0, Wm - t.shape[2], 0, Hm - t.shape[1]))  # noqa: E731  zeros = invalid
        depth = torch.cat([pad(d) for d, _ in parts])  # S,Hm,Wm
        lookup = depth_lookup(depth, conf.max_spread)
    K = torch.tensor(np.stack([scene.views[s].K for s in sources]), dtype=dtype, device=device)
    T = torch.tensor(np.stack([scene.views[s].T for s in sources]), dtype=dtype, device=device)
    cache.note_peak()
    return depth, lookup, [m.attr for m in maps], K, T


def _nearest(attrs: list[torch.Tensor], xy: torch.Tensor) -> torch.Tensor:
    """S attribute maps (H_j,W_j,C), positions xy (S,2,K) -> (S,C,K) values at the nearest pixels
    (clamped into each map)."""
    picked = []
    for j, a in enumerate(attrs):
        H, W, C = a.shape
        x = torch.round(xy[j, 0]).clamp(0, W - 1).long()  # K
        y = torch.round(xy[j, 1]).clamp(0, H - 1).long()  # K
        picked.append(a.reshape(H * W, C).index_select(0, y * W + x).T)  # C,K
    return torch.stack(picked)  # S,C,K


def consumed_pixels(xy: torch.Tensor, size: tuple[int, int], radius: float) -> torch.Tensor:
    """Positions xy (2,M) in a view of size (H, W) -> flat pixel indices (y * W + x) (M',) that
    they consume: every pixel less than ``radius`` (minus MARK_SLACK) from a position along
    both axes, which includes its nearest pixel, or with radius - MARK_SLACK <= 0.5 the nearest
    pixel only (rounded half to even); pixels outside the view dropped (duplicates kept)."""
    h, w = size
    reach = radius - MARK_SLACK
    if reach <= 0.5:
        uv = torch.round(xy).long()  # 2,M
    else:
        base = torch.floor(xy).long()  # 2,M
        span = int(np.ceil(reach))
        picks = []
        for dy in range(-span + 1, span + 1):
            for dx in range(-span + 1, span + 1):
                c = base + torch.tensor([[dx], [dy]], device=xy.device)  # 2,M
                picks.append(c[:, ((c - xy).abs() < reach).all(dim=0)])  # 2,M'
        uv = torch.cat(picks, dim=1)  # 2,M''
    inside = (uv[0] >= 0) & (uv[0] < w) & (uv[1] >= 0) & (uv[1] < h)  # M''
    return uv[1, inside] * w + uv[0, inside]  # M'


def _masked_mean(ref: torch.Tensor, src: torch.Tensor, agree: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """ref (C,K), src (S,C,K), agree (S,K), count (K,) -> (C,K) mean over the reference and agreeing sources."""
    src = torch.where(agree.unsqueeze(1), src, torch.zeros_like(src))  # S,C,K
    return (ref + src.sum(dim=0)) / count  # C,K


def fuse_reference(conf: FusionConfig, scene: Scene, r: int, sources: list[int], cache: MapCache,
                   marks: FusedPixels, dev, dtype, want_normals: bool,
                   chunk: int) -> tuple[list[FusedPoints], tuple[int, int, int, int]]:
    """The points of reference view ``r`` (its candidate pixels checked against ``sources``) with
    torch operations, one part per chunk, and the pixel counts (with depth, confident,
    candidates, kept)."""
    view = scene.views[r]
    ref = cache.get(r)
    valid = ref.depth > 0
    confident = valid & (ref.confidence >= conf.conf)
    fused = torch.from_numpy(marks.get(r)).to(dev) if conf.mark_fused else torch.zeros_like(valid)
    candidates = confident & ~fused
    counts = [int(valid.sum()), int(confident.sum()), int(candidates.sum())]
    if not sources or not counts[2]:
        return [], (*counts, 0)
    H, W = ref.depth.shape
    src_depth, src_lookup, src_attr, K_src, T_src = _stack_sources(cache, scene, sources, conf, dev, dtype)
    S = len(sources)
    K_ref = torch.tensor(view.K, dtype=dtype, device=dev)
    T_ref = torch.tensor(view.T, dtype=dtype, device=dev)
    K_inv = torch.linalg.inv(K_ref)
    R_ref_t, t_ref = T_ref[:3, :3].T, T_ref[:3, 3]
    R_src_t = T_src[:, :3, :3].transpose(1, 2)  # S,3,3
    alive = [marks.alive(s) for s in sources]
    sizes = [(scene.views[s].height, scene.views[s].width) for s in sources]
    flat_depth = ref.depth.reshape(-1)
    flat_attr = ref.attr.reshape(H * W, -1)  # HW,C
    idx_all = torch.nonzero(candidates.reshape(-1)).squeeze(1)
    step = max(1024, chunk // S)
    out: list[FusedPoints] = []
    kept_total = 0
    for idx in idx_all.split(step):
        pix = torch.stack([(idx % W), (idx // W)]).to(dtype)  # 2,N
        d = flat_depth.index_select(0, idx)  # N
        rep = reproject(d, pix, K_ref, T_ref, src_depth, K_src, T_src, src_lookup=src_lookup,
                        max_spread=conf.max_spread)
        if conf.method == "dynamic":
            keep, agree = dynamic_agreement(rep, pix_base=conf.pix_base, depth_base=conf.depth_base,
                                             min_level=conf.min_views)
        else:
            keep, agree = static_agreement(rep, max_reproj=conf.max_reproj, max_depth_diff=conf.max_depth_diff,
                                           min_views=conf.min_views)
        k = torch.nonzero(keep).squeeze(1)  # K
        if k.numel() == 0:
            continue
        A = agree.index_select(1, k)  # S,K
        count = 1.0 + A.sum(dim=0).to(dtype)  # K
        xy = rep.src_at.index_select(2, k)  # S,2,K   where each source's depth was read
        dk = d.index_select(0, k)  # K
        pk = torch.cat([pix.index_select(1, k), torch.ones_like(dk).unsqueeze(0)])  # 3,K
        X_ref = (K_inv @ pk) * dk  # 3,K   reference camera frame
        X = _masked_mean(X_ref, rep.src_points.index_select(2, k), A, count) if conf.average else X_ref  # 3,K
        xyz = (R_ref_t @ (X - t_ref.unsqueeze(1))).T  # K,3   world
        at = _nearest(src_attr, xy)  # S,C,K   colour, confidence, normal of the source pixels read
        idx_k = idx.index_select(0, k)  # K   flat reference pixels kept
        ref_at = flat_attr.index_select(0, idx_k).T  # C,K
        if want_normals:  # normals to world, then one mean over every attribute
            at = torch.cat([at[:, :4], R_src_t @ at[:, 4:7]], dim=1)  # S,7,K
            ref_at = torch.cat([ref_at[:4], R_ref_t @ ref_at[4:7]])  # 7,K
        mean = _masked_mean(ref_at, at, A, count)  # C,K   rgb, confidence (, normal)
        agree_np = A.cpu().numpy()  # S,K
        if conf.mark_fused:
            for j, s in enumerate(sources):
                if alive[j] and agree_np[j].any():
                    marks.mark(s, consumed_pixels(xy[j][:, A[j]], sizes[j], conf.mark_radius).cpu().numpy())
        out.append(_points(r, idx_k.cpu().numpy(), xyz.cpu().numpy(), mean.T.cpu().numpy(),
                           ref_at[4:7].T.cpu().numpy() if want_normals else None, agree_np.T, sources))
        kept_total += int(k.numel())
    return out, (*counts, kept_total)


def _points(r: int, idx: np.ndarray, xyz: np.ndarray, mean: np.ndarray, ref_normal: np.ndarray | None,
            agree: np.ndarray, sources: list[int]) -> FusedPoints:
    """The K points kept from reference view ``r``: flat reference pixels idx (K,), world
    positions xyz (K,3), mean attributes (K,C) (rgb, confidence, and with C = 7 the summed-up
    world normal), the reference's own world normal (K,3) or None, agree (K,S) bool."""
    K = idx.shape[0]
    normals = None
    if ref_normal is not None:  # the mean normal, or the reference's where the views cancel out
        n = mean[:, 4:7]  # K,3
        norm = np.sqrt((n * n).sum(axis=1, keepdims=True))  # K,1
        n_ref = ref_normal / np.maximum(np.sqrt((ref_normal * ref_normal).sum(axis=1, keepdims=True)), 1e-12)
        normals = np.where(norm > 1e-6, n / np.maximum(norm, 1e-12), n_ref).astype(np.float32)  # K,3
    vis_mask = np.ones((K, 1 + agree.shape[1]), np.bool_)  # K,1+S   the reference, then the sources
    vis_mask[:, 1:] = agree
    vis_ids = np.asarray([r] + list(sources), np.uint32)  # 1+S
    return FusedPoints(
        xyz=np.ascontiguousarray(xyz, dtype=np.float32),
        rgb=np.clip(np.round(mean[:, :3]), 0, 255).astype(np.uint8),
        normals=normals,
        confidence=mean[:, 3].astype(np.float32),
        vis_counts=vis_mask.sum(axis=1).astype(np.uint32),
        vis_indices=vis_ids[np.nonzero(vis_mask)[1]],  # point after point
        origin=np.stack([np.full(K, r, np.int64), idx.astype(np.int64)], 1),
    )
