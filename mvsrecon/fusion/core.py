"""Depth-map fusion: consistency-check every reference pixel against its source views and emit
one coloured, oriented 3D point per consistent surface sample.

For each reference view (in scene order) and each of its pixels with depth and enough
confidence, the round trip through the reference's ranked sources (project into the source,
read its depth robustly, project back; see :mod:`mvsrecon.geometry.consistency`) feeds the
dynamic or static check. A kept pixel becomes the mean of the reference's 3D point and the
agreeing sources' points; its colour, normal (rotated to world) and confidence are the means
over the same views (read at the nearest pixel of each source), and its visibility is the
reference plus the agreeing sources.

Two implementations make the same points (up to float rounding at a threshold): on the CPU the
compiled kernels of :mod:`.kernels`, one pass per (pixel, source) pair over views held in a
:class:`~.workspace.ViewBank`; on any torch device (CUDA) tensor operations batched over
sources and chunked over pixels, over a :class:`~.workspace.MapCache`.

Duplicates: a kept pixel marks the source pixels it agreed with as *fused* (by default the
pixels each agreeing depth was interpolated from, ``mark_radius``), and fused pixels are not
emitted again when their view becomes the reference (as COLMAP's fusion does). The
only state kept across references is that 1-bit-per-pixel mask of the views not yet processed;
the maps themselves are held for a reference and its sources (plus one), so memory does not grow
with the number of views. ``voxel`` additionally merges the points falling in one voxel.
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F

from ..depth.workspace import normal_path, views_with_depth
from ..errors import InputError, WorkspaceError
from ..geometry.consistency import (MAX_SPREAD, DepthLookup, depth_lookup, dynamic_agreement, reproject,
                                    round_trip_maps, static_agreement)
from ..scene.model import Scene
from ..stage import emit
from .workspace import MapCache, ViewBank

METHODS = ("dynamic", "static")
MARK_SLACK = 1e-3
"""px: a pixel at exactly ``mark_radius`` from a read position (common: the slow read path
lands on pixel centres) is not consumed, whatever the rounding of float32 or float64 says."""


@dataclass
class FusionConfig:
    """Options of the fusion stage (every field is hashed into stage.json)."""

    method: str = "dynamic"
    """Consistency check: 'dynamic' (Yan et al. 2020, MVSFormer's Tanks-and-Temples setting) or
    'static' (fixed thresholds, MVSFormer's DTU setting)."""
    conf: float = 0.5
    """Minimum confidence of a reference pixel (static also drops source pixels below it)."""
    num_sources: int = 10
    """Number of ranked source views each reference is checked against."""
    pix_base: float = 4.0
    """dynamic: a source agrees at level n when its reprojection error is below n / pix_base px."""
    depth_base: float = 1300.0
    """dynamic: ... and its relative depth difference is below n / depth_base."""
    max_reproj: float = 1.0
    """static: largest reprojection error (pixels) of an agreeing source."""
    max_depth_diff: float = 0.01
    """static: largest relative depth difference of an agreeing source."""
    min_views: int = 2
    """static: number of agreeing sources needed (the reference itself not counted)."""
    voxel: float | None = None
    """Merge the points inside each voxel of this size (world units); None = no merging."""
    max_spread: float = MAX_SPREAD
    """Relative spread of inverse depth within which the four source pixels around a read position
    count as one surface (read bilinearly); beyond it only those that agree with the nearest pixel
    are read (depth edges, outliers; see ``geometry.consistency.sample_depth``)."""
    mark_fused: bool = True
    """Mark the source pixels that a point was fused from, so they are not emitted again."""
    mark_radius: float = 1.0
    """Which source pixels a point consumes: the nearest to where each agreeing source's depth
    was read and every pixel less than this (px, along both axes) from there. 1: the pixels the
    depth was interpolated from (a surface sample is emitted about once); 0.5: the nearest only
    (a denser cloud where views see the surface at different scales)."""
    average: bool = True
    """Place a point at the mean of the reference's and the agreeing sources' 3D points (False:
    at the reference pixel's own point; colour, normal and confidence are averaged either way)."""

    def validate(self) -> None:
        """Raise InputError for values no run can use."""
        if self.method not in METHODS:
            raise InputError(f"unknown fusion method '{self.method}'", fix=f"use one of: {', '.join(METHODS)}")
        if not 0.0 <= self.conf <= 1.0:
            raise InputError(f"--conf must be in [0, 1], got {self.conf}", fix="confidences are in [0, 1]; try 0.5")
        if self.num_sources < 1:
            raise InputError(f"--num-sources must be at least 1, got {self.num_sources}")
        if self.pix_base <= 0 or self.depth_base <= 0 or self.max_reproj <= 0 or self.max_depth_diff <= 0:
            raise InputError("consistency thresholds must be positive")
        if self.min_views < 1:
            raise InputError(f"--min-views must be at least 1, got {self.min_views}")
        if not self.max_spread >= 0:
            raise InputError(f"--max-spread must be non-negative, got {self.max_spread}",
                             fix=f"the default is {MAX_SPREAD}")
        if not 0.0 < self.mark_radius <= 2.0:
            raise InputError(f"--mark-radius must be in (0, 2] pixels, got {self.mark_radius}",
                             fix="1 marks the pixels a depth was read from; 0.5 the nearest only")
        if self.voxel is not None and not self.voxel > 0:
            raise InputError(f"--voxel must be positive, got {self.voxel}")


@dataclass
class FusedPoints:
    """A fused cloud; P points, V visibility entries."""

    xyz: np.ndarray
    """(P,3) float32 world coordinates."""
    rgb: np.ndarray
    """(P,3) uint8 colours (mean over the views a point was fused from)."""
    normals: np.ndarray | None
    """(P,3) float32 unit normals in world coordinates, or None when the workspace has no normal maps."""
    confidence: np.ndarray
    """(P,) float32 mean confidence over the views a point was fused from."""
    vis_counts: np.ndarray
    """(P,) uint32 number of views a point was fused from (the reference and the agreeing sources)."""
    vis_indices: np.ndarray
    """(V,) uint32 those views' indices into ``Scene.views``, point after point (V = vis_counts.sum())."""
    origin: np.ndarray | None = None
    """(P,2) int64 (reference view index, flat pixel index y * W + x) each point was made from;
    None after voxel merging."""

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @classmethod
    def empty(cls, with_normals: bool) -> "FusedPoints":
        return cls(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8),
                   np.zeros((0, 3), np.float32) if with_normals else None, np.zeros(0, np.float32),
                   np.zeros(0, np.uint32), np.zeros(0, np.uint32), np.zeros((0, 2), np.int64))

    @classmethod
    def concatenate(cls, parts: list["FusedPoints"], with_normals: bool) -> "FusedPoints":
        if not parts:
            return cls.empty(with_normals)

        def cat(name):  # np.concatenate allocates with np.empty: see ViewBank for why np.zeros
            arrays = [getattr(p, name) for p in parts]
            out = np.zeros((sum(a.shape[0] for a in arrays), *arrays[0].shape[1:]), arrays[0].dtype)
            at = 0
            for a in arrays:
                out[at:at + a.shape[0]] = a
                at += a.shape[0]
            return out

        origin = cat("origin") if all(p.origin is not None for p in parts) else None
        return cls(cat("xyz"), cat("rgb"), cat("normals") if with_normals else None, cat("confidence"),
                   cat("vis_counts"), cat("vis_indices"), origin)


@dataclass
class FusionSummary:
    """What a fusion run did (pixel counts are over all reference views)."""

    views: int = 0
    """Reference views fused."""
    views_without_depth: int = 0
    pixels: int = 0
    """Reference pixels with a depth."""
    low_confidence: int = 0
    """... of which below ``conf``."""
    already_fused: int = 0
    """... of which already fused into a point of an earlier reference."""
    inconsistent: int = 0
    """... of which failed the consistency check."""
    kept: int = 0
    """... of which became points."""
    points: int = 0
    """Points written (after voxel merging)."""
    seconds: float = 0.0
    device: str = "cpu"
    backend: str = "kernels"
    """What did the work: 'kernels' (compiled CPU kernels) or 'torch' (tensor operations on ``device``)."""
    peak_cache_bytes: int = 0
    per_view: list[dict[str, Any]] = field(default_factory=list)
    num_src: int = 0
    """Most source views a reference was checked against (fewer than asked when the ranked lists are shorter)."""
    warnings: list[str] = field(default_factory=list)
    reused: bool = False
    """run_fusion found the cloud already made with these options (the marker's summary, returned)."""

    def fractions(self) -> dict[str, float]:
        """Fraction of the depth pixels removed by each test, and kept."""
        n = max(1, self.pixels)
        return {"low_confidence": self.low_confidence / n, "already_fused": self.already_fused / n,
                "inconsistent": self.inconsistent / n, "kept": self.kept / n}


class FusedPixels:
    """1 bit per pixel of each view not yet used as reference: set when the pixel was fused."""

    def __init__(self, scene: Scene):
        self._shape = {i: (v.height, v.width) for i, v in enumerate(scene.views)}
        self._bits: dict[int, np.ndarray] = {}
        self._done: set[int] = set()

    def alive(self, index: int) -> bool:
        return index not in self._done

    def get(self, index: int) -> np.ndarray:
        """(H,W) bool mask of the fused pixels of view ``index``."""
        h, w = self._shape[index]
        if index not in self._bits:
            return np.zeros((h, w), bool)
        return np.unpackbits(self._bits[index], count=h * w).astype(bool).reshape(h, w)

    def mark(self, index: int, flat: np.ndarray) -> None:
        """Set the bits of the flat pixel indices ``flat`` (M,) of view ``index``."""
        if not self.alive(index) or flat.size == 0:
            return
        from .kernels import set_bits

        if index not in self._bits:
            h, w = self._shape[index]
            self._bits[index] = np.zeros((h * w + 7) // 8, np.uint8)
        set_bits(self._bits[index], np.ascontiguousarray(flat, dtype=np.int64))

    def merge(self, index: int, mask: np.ndarray) -> None:
        """Set the pixels where ``mask`` (H*W,) uint8 or bool is non-zero."""
        if not self.alive(index) or not mask.any():
            return
        packed = np.packbits(mask.astype(bool, copy=False))
        if index in self._bits:
            np.bitwise_or(self._bits[index], packed, out=self._bits[index])
        else:
            self._bits[index] = packed

    def drop(self, index: int) -> None:
        self._bits.pop(index, None)
        self._done.add(index)


def resolve_device(device: str | torch.device | None) -> torch.device:
    if device in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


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


def fuse_scene(conf: FusionConfig, scene: Scene, root: str | Path, *, device: str | torch.device | None = "auto",
               chunk: int = 1 << 20, cache_size: int | None = None, dtype: torch.dtype = torch.float32,
               progress: Callable[..., Any] | None = None, threads: int | None = None,
               backend: str = "auto", parts_only: bool = False) -> tuple[FusedPoints, FusionSummary]:
    """Fuse the depth maps of ``scene`` stored under ``root`` into one cloud.

    ``chunk`` bounds the number of (pixel, source) pairs processed at once; ``cache_size`` the
    number of views kept in memory between references (default: ``num_sources + 2``; the
    kernels hold at least a reference and its sources at once). ``progress`` gets stage
    "fusion" events: start, then an item per reference view (``points`` kept, ``seconds``); the
    stage (run_fusion) sends the end. ``threads`` sets the CPU threads (torch's and the
    kernels') for the run (None: the defaults, all cores). ``backend``: "kernels" (compiled CPU
    kernels, :mod:`.kernels`), "torch" (tensor operations, any device) or "auto" (kernels on
    the CPU, torch elsewhere); both make the same points up to float rounding. Returns the
    points and a :class:`FusionSummary`; with ``parts_only`` the points as a list of parts in
    order (what :func:`.output.write_fused` streams without one more copy of the cloud; not
    with ``voxel``).
    """
    conf.validate()
    root = Path(root)
    t0 = time.perf_counter()
    dev = resolve_device(device)
    if backend not in ("auto", "kernels", "torch"):
        raise InputError(f"unknown fusion backend '{backend}'", fix="use auto, kernels or torch")
    if backend == "auto":
        backend = "kernels" if dev.type == "cpu" else "torch"
    if backend == "kernels" and dev.type != "cpu":
        raise InputError(f"the compiled fusion kernels run on the CPU, not on {dev}", fix="use --device cpu")
    if threads is not None and dev.type == "cpu":
        import numba

        previous = torch.get_num_threads(), numba.get_num_threads()
        torch.set_num_threads(max(1, int(threads)))
        numba.set_num_threads(min(max(1, int(threads)), numba.config.NUMBA_NUM_THREADS))
        try:
            return fuse_scene(conf, scene, root, device=dev, chunk=chunk, cache_size=cache_size, dtype=dtype,
                              progress=progress, backend=backend, parts_only=parts_only)
        finally:
            torch.set_num_threads(previous[0])
            numba.set_num_threads(previous[1])
    with small_pages():
        parts, summary, with_normals = _fuse_views(conf, scene, root, dev, chunk, cache_size, dtype, progress,
                                                   backend, t0)
        if parts_only:
            if conf.voxel:
                raise InputError("voxel merging needs the whole cloud", fix="call without parts_only")
            parts = parts or [FusedPoints.empty(with_normals)]
            _finish(parts, summary, t0)
            return parts, summary
        points = FusedPoints.concatenate(parts, with_normals)
    if conf.voxel:
        points = voxel_merge(points, conf.voxel)
    _finish(points, summary, t0)
    return points, summary


@contextlib.contextmanager
def small_pages():
    """Context: numpy's large arrays without transparent huge pages (numpy advises them by
    default, ``NUMPY_MADVISE_HUGEPAGE``). Where the kernel backs advised memory by compacting on
    the fault, first touches stall: on this project's VM the first fill of a 0.9 GB view bank took
    8 s with the advice and 0.4 s without. Restores numpy's setting on exit."""
    try:
        from numpy._core import multiarray
    except ImportError:  # numpy < 2
        from numpy.core import multiarray  # type: ignore[no-redef]
    setter = getattr(multiarray, "_set_madvise_hugepage", None)
    if setter is None:
        yield
        return
    previous = setter(False)
    try:
        yield
    finally:
        setter(previous)


def _fuse_views(conf: FusionConfig, scene: Scene, root: Path, dev: torch.device, chunk: int,
                cache_size: int | None, dtype: torch.dtype, progress: Callable[..., Any] | None, backend: str,
                t0: float) -> tuple[list[FusedPoints], FusionSummary, bool]:
    """:func:`fuse_scene` once its options are resolved: the points in parts (a reference's
    chunk each, no voxel merging), the summary so far, and whether the points have normals."""
    have = views_with_depth(scene, root)
    have_set = set(have)
    if not any(int(s) in have_set and int(s) != i for i in have for s, _ in scene.views[i].sources):
        raise WorkspaceError("no view lists a source view with a depth map, so nothing can be checked for "
                             "consistency", root / "scene.json",
                             "the scene needs source views (`mvsrecon prepare` computes them)")
    want_normals = all(normal_path(root, scene.views[i].name).is_file() for i in have)
    capacity = cache_size if cache_size else conf.num_sources + 2
    if backend == "kernels":
        np_dtype = np.float64 if dtype == torch.float64 else np.float32
        # a reference and its sources must be in the bank at once
        store = ViewBank(scene, root, have, slots=max(capacity, conf.num_sources + 1), want_normals=want_normals,
                         source_min_confidence=conf.conf if conf.method == "static" else None,
                         max_spread=conf.max_spread, dtype=np_dtype)
    else:
        store = MapCache(scene, root, capacity=capacity, want_normals=want_normals, device=dev, dtype=dtype)
    marks = FusedPixels(scene)
    summary = FusionSummary(views_without_depth=len(scene.views) - len(have), device=str(dev), backend=backend)
    parts: list[FusedPoints] = []
    emit(progress, "fusion", "start", "views", total=len(have))
    for r in have:
        tv = time.perf_counter()
        view = scene.views[r]
        sources = [int(s) for s, _ in view.sources if int(s) in have_set and int(s) != r][:conf.num_sources]
        if backend == "kernels":
            part, (n_valid, n_conf, n_cand, kept_here) = _fuse_reference_cpu(conf, scene, r, sources, store, marks,
                                                                             chunk)
        else:
            part, (n_valid, n_conf, n_cand, kept_here) = _fuse_reference(conf, scene, r, sources, store, marks, dev,
                                                                         dtype, want_normals, chunk)
        parts += part
        marks.drop(r)
        summary.views += 1
        summary.pixels += n_valid
        summary.low_confidence += n_valid - n_conf
        summary.already_fused += n_conf - n_cand
        summary.inconsistent += n_cand - kept_here
        summary.kept += kept_here
        seconds = time.perf_counter() - tv
        summary.per_view.append({"name": view.name, "sources": len(sources), "pixels": n_valid,
                                 "kept": kept_here, "seconds": round(seconds, 4)})
        emit(progress, "fusion", "item", view.name, "done", points=kept_here, seconds=seconds)
    summary.peak_cache_bytes = store.peak_bytes
    return parts, summary, want_normals


def _finish(points: FusedPoints | list[FusedPoints], summary: FusionSummary, t0: float):
    """Complete the summary with the number of points and the time."""
    summary.points = len(points) if isinstance(points, FusedPoints) else sum(len(p) for p in points)
    summary.seconds = time.perf_counter() - t0


def _fuse_reference(conf: FusionConfig, scene: Scene, r: int, sources: list[int], cache: MapCache,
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
            keep, agree = dynamic_agreement(rep, pix_base=conf.pix_base, depth_base=conf.depth_base)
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


def _relative_maps(view, src_views) -> tuple[np.ndarray, ...]:
    """:func:`~mvsrecon.geometry.consistency.round_trip_maps` of ``view`` and ``src_views`` in
    float64 numpy, as the kernels take them: fwd (S,3,3), ft (S,3), back (S,3,3), bt (S,3),
    kinv (3,3), and R_src_t (S,3,3) the sources' camera-to-world rotations."""
    t64 = lambda a: torch.as_tensor(np.asarray(a, np.float64))  # noqa: E731
    T_src = np.stack([np.asarray(v.T, np.float64) for v in src_views])  # S,4,4
    maps = round_trip_maps(t64(view.K), t64(view.T), t64(np.stack([v.K for v in src_views])), t64(T_src))
    fwd, ft, back, bt, kinv = (np.ascontiguousarray(m.numpy()) for m in maps)
    return fwd, ft, back, bt, kinv, np.ascontiguousarray(T_src[:, :3, :3].transpose(0, 2, 1))


def _fuse_reference_cpu(conf: FusionConfig, scene: Scene, r: int, sources: list[int], bank: ViewBank,
                        marks: FusedPixels, chunk: int) -> tuple[list[FusedPoints], tuple[int, int, int, int]]:
    """:func:`_fuse_reference` with the compiled kernel :func:`.kernels.fuse_pixels` (CPU; one
    pass per (pixel, source) pair, the sources read in place from the bank's slots)."""
    from . import kernels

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
    fwd, ft, back, bt, kinv, R_src_t = _relative_maps(view, [scene.views[s] for s in sources])
    T_ref = np.asarray(view.T, np.float64)
    R_ref_t, t_ref = np.ascontiguousarray(T_ref[:3, :3].T), T_ref[:3, 3].copy()  # camera-to-world rotation
    sizes = np.asarray([bank.size(s) for s in sources], np.int64)  # S,2
    ref_rgb = np.ascontiguousarray(bank.rgb[ref_slot, :H, :W])  # H,W,3   (views when the view is full-size)
    ref_attr = np.ascontiguousarray(bank.attr[ref_slot, :H, :W])  # H,W,A
    C = 3 + ref_attr.shape[2]  # the means: rgb, confidence (, normal)
    tiny = float(np.finfo(bank.depth.dtype).tiny)
    dynamic = conf.method == "dynamic"
    thr_a, thr_b = (conf.pix_base, conf.depth_base) if dynamic else (conf.max_reproj, conf.max_depth_diff)
    alive = [conf.mark_fused and marks.alive(s) for s in sources]
    Hm, Wm = bank.depth.shape[1:]
    mark = np.zeros((S, Hm * Wm) if any(alive) else (0, 1), np.uint8)
    view_ids = np.asarray([r] + sources, np.int64)  # 1+S
    step = max(1024, chunk // S)
    out: list[FusedPoints] = []
    kept_total = 0
    for start in range(0, idx_all.size, step):
        idx = idx_all[start:start + step]  # N
        N = idx.size
        keep = np.zeros(N, np.bool_)
        agree = np.zeros((N, S), np.bool_)  # np.zeros, not np.empty: see ViewBank
        xyz = np.zeros((N, 3), np.float64)
        attr = np.zeros((N, C), np.float64)
        ref_normal = np.zeros((N, 3), np.float64)
        kernels.fuse_pixels(idx, depth, ref_rgb, ref_attr, R_ref_t, kinv, slots, sizes, fwd, ft, back, bt, R_src_t,
                            bank.inv, bank.rgb, bank.attr, dynamic, float(thr_a), float(thr_b), int(conf.min_views),
                            float(conf.max_spread), tiny, bool(conf.average), mark,
                            float(conf.mark_radius) - MARK_SLACK, keep, agree, xyz, attr, ref_normal)
        K = int(keep.sum())
        if K == 0:
            continue
        V = K + int(agree[keep].sum())
        pts = FusedPoints(xyz=np.zeros((K, 3), np.float32), rgb=np.zeros((K, 3), np.uint8),
                          normals=np.zeros((K, 3), np.float32) if C == 7 else None,
                          confidence=np.zeros(K, np.float32), vis_counts=np.zeros(K, np.uint32),
                          vis_indices=np.zeros(V, np.uint32), origin=np.zeros((K, 2), np.int64))
        pts.origin[:, 0] = r
        pixel = np.zeros(K, np.int64)
        kernels.emit_points(keep, idx, xyz, attr, ref_normal, agree, R_ref_t, t_ref, view_ids, pts.xyz, pts.rgb,
                            pts.normals if C == 7 else np.empty((0, 3), np.float32), pts.confidence,
                            pts.vis_counts, pts.vis_indices, pixel)
        pts.origin[:, 1] = pixel
        out.append(pts)
        kept_total += K
    for j, s in enumerate(sources):
        if alive[j]:
            h, w = sizes[j]
            marks.merge(s, mark[j, :h * w])
    return out, (*counts, kept_total)


def voxel_merge(points: FusedPoints, voxel: float) -> FusedPoints:
    """Merge the points of each ``voxel``-sized cell: mean position, colour and confidence,
    normalised summed normal, union of the visibility lists."""
    if len(points) == 0:
        return points
    keys = np.floor(points.xyz.astype(np.float64) / voxel).astype(np.int64)  # P,3
    keys -= keys.min(axis=0)
    span = keys.max(axis=0).astype(np.float64) + 1
    if float(np.prod(span)) < 2.0 ** 62:
        code = (keys[:, 0] * int(span[1]) + keys[:, 1]) * int(span[2]) + keys[:, 2]
        _, group, counts = np.unique(code, return_inverse=True, return_counts=True)
    else:
        _, group, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    group = group.reshape(-1)
    G = counts.size
    mean = lambda a: np.stack([np.bincount(group, weights=a[:, c], minlength=G) for c in range(a.shape[1])], 1)  # noqa: E731
    xyz = (mean(points.xyz.astype(np.float64)) / counts[:, None]).astype(np.float32)
    rgb = np.clip(np.round(mean(points.rgb.astype(np.float64)) / counts[:, None]), 0, 255).astype(np.uint8)
    confidence = (np.bincount(group, weights=points.confidence, minlength=G) / counts).astype(np.float32)
    normals = None
    if points.normals is not None:
        n = mean(points.normals.astype(np.float64))
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        normals = (n / np.maximum(norm, 1e-12)).astype(np.float32)
    owner = np.repeat(np.arange(len(points)), points.vis_counts.astype(np.int64))
    n_views = int(points.vis_indices.max()) + 1 if points.vis_indices.size else 1
    pair = np.unique(group[owner].astype(np.int64) * n_views + points.vis_indices.astype(np.int64))
    vis_counts = np.bincount(pair // n_views, minlength=G).astype(np.uint32)
    vis_indices = (pair % n_views).astype(np.uint32)
    return FusedPoints(xyz, rgb, normals, confidence, vis_counts, vis_indices)
