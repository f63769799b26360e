"""The compiled-kernel backend of fusion (CPU): :func:`.kernels.fuse_pixels` over a reference's
pixels in chunks, the views in a ``ViewBank``, then :func:`.kernels.emit_points` into points."""
from __future__ import annotations

import numpy as np
import torch

from ..geometry.consistency import round_trip_maps
from ..scene.model import Scene
from . import kernels
from .types import MARK_SLACK, FusedPixels, FusedPoints
from .config import FusionConfig
from .workspace import ViewBank


def relative_maps(view, src_views) -> tuple[kernels.RoundTrip, np.ndarray]:
    """:func:`~mvsrecon.geometry.consistency.round_trip_maps` of ``view`` and ``src_views`` in
    float64 numpy, as the kernels take them, and (S,3,3) the sources' camera-to-world rotations."""
    t64 = lambda a: torch.as_tensor(np.asarray(a, np.float64))  # noqa: E731
    T_src = np.stack([np.asarray(v.T, np.float64) for v in src_views])  # S,4,4
    maps = round_trip_maps(t64(view.K), t64(view.T), t64(np.stack([v.K for v in src_views])), t64(T_src))
    return (kernels.RoundTrip(*(np.ascontiguousarray(m.numpy()) for m in maps)),
            np.ascontiguousarray(T_src[:, :3, :3].transpose(0, 2, 1)))


def fuse_reference(conf: FusionConfig, scene: Scene, r: int, sources: list[int], bank: ViewBank,
                   marks: FusedPixels, chunk: int) -> tuple[list[FusedPoints], tuple[int, int, int, int]]:
    """The points of reference view ``r`` (its candidate pixels checked against ``sources``), one
    part per chunk, and the pixel counts (with depth, confident, candidates, kept)."""
    view = scene.views[r]
    H, W = view.height, view.width
    slot_all = bank.load([r] + sources)
    ref_slot, slots = int(slot_all[0]), slot_all[1:]
    depth, confidence = bank.depth[ref_slot, :H, :W], bank.confidence[ref_slot, :H, :W]
    if (H, W) != bank.depth.shape[1:]:  # a smaller view: contiguous copies (one compiled kernel variant)
        depth = np.ascontiguousarray(depth)
    valid = depth > 0
    confident = valid & (confidence >= conf.conf)
    candidates = confident & ~marks.get(r) if conf.mark_fused else confident
    idx_all = np.flatnonzero(candidates)
    counts = [int(valid.sum()), int(confident.sum()), int(idx_all.size)]
    if not sources or not idx_all.size:
        return [], (*counts, 0)
    S = len(sources)
    maps, rot_src = relative_maps(view, [scene.views[s] for s in sources])
    T_ref = np.asarray(view.T, np.float64)
    ref = kernels.Reference(depth=depth, rgb=np.ascontiguousarray(bank.rgb[ref_slot, :H, :W]),
                            attr=np.ascontiguousarray(bank.attr[ref_slot, :H, :W]),
                            rot=np.ascontiguousarray(T_ref[:3, :3].T), t=T_ref[:3, 3].copy())
    sizes = np.asarray([bank.size(s) for s in sources], np.int64)  # S,2
    src = kernels.Sources(slots=slots, sizes=sizes, rot=rot_src, inv=bank.inv, rgb=bank.rgb, attr=bank.attr)
    C = 3 + ref.attr.shape[2]  # the means: rgb, confidence (, normal)
    dynamic = conf.method == "dynamic"
    thr_a, thr_b = (conf.pix_base, conf.depth_base) if dynamic else (conf.max_reproj, conf.max_depth_diff)
    opt = kernels.Options(dynamic=dynamic, thr_a=float(thr_a), thr_b=float(thr_b), min_views=int(conf.min_views),
                          max_spread=float(conf.max_spread), tiny=float(np.finfo(bank.depth.dtype).tiny),
                          average=bool(conf.average), mark_radius=float(conf.mark_radius) - MARK_SLACK)
    alive = [conf.mark_fused and marks.alive(s) for s in sources]
    mark = np.zeros((S, bank.depth[0].size) if any(alive) else (0, 1), np.uint8)  # S,Hm*Wm
    view_ids = np.asarray([r] + sources, np.int64)  # 1+S
    step = max(1024, chunk // S)
    parts: list[FusedPoints] = []
    kept_total = 0
    for start in range(0, idx_all.size, step):
        idx = idx_all[start:start + step]  # N
        N = idx.size
        out = kernels.Outputs(keep=np.zeros(N, np.bool_), agree=np.zeros((N, S), np.bool_),  # np.zeros: see ViewBank
                              xyz=np.zeros((N, 3)), attr=np.zeros((N, C)), ref_normal=np.zeros((N, 3)), mark=mark)
        kernels.fuse_pixels(idx, ref, src, maps, opt, out)
        K = int(out.keep.sum())
        if K == 0:
            continue
        V = K + int(out.agree[out.keep].sum())
        pts = FusedPoints(xyz=np.zeros((K, 3), np.float32), rgb=np.zeros((K, 3), np.uint8),
                          normals=np.zeros((K, 3), np.float32) if C == 7 else None,
                          confidence=np.zeros(K, np.float32), vis_counts=np.zeros(K, np.uint32),
                          vis_indices=np.zeros(V, np.uint32), origin=np.zeros((K, 2), np.int64))
        kernels.emit_points(idx, out, ref, view_ids, kernels.Records(
            xyz=pts.xyz, rgb=pts.rgb, normal=pts.normals if C == 7 else np.empty((0, 3), np.float32),
            confidence=pts.confidence, counts=pts.vis_counts, vis=pts.vis_indices, origin=pts.origin))
        parts.append(pts)
        kept_total += K
    for j, s in enumerate(sources):
        if alive[j]:
            h, w = sizes[j]
            marks.merge(s, mark[j, :h * w])
    return parts, (*counts, kept_total)
