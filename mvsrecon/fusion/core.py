"""Depth-map fusion: consistency-check every reference pixel against its source views and emit
one coloured, oriented 3D point per consistent surface sample.

For each reference view (in scene order) and each of its pixels with depth and enough
confidence, the round trip through the reference's ranked sources (project into the source,
read its depth robustly, project back; see :mod:`mvsrecon.geometry.consistency`) feeds the
dynamic or static check. A kept pixel becomes the mean of the reference's 3D point and the
agreeing sources' points; its colour, normal (rotated to world) and confidence are the means
over the same views (read at the nearest pixel of each source), and its visibility is the
reference plus the agreeing sources. :func:`fuse_scene` runs one of two backends that make the
same points (up to float rounding at a threshold): compiled CPU kernels
(:mod:`.kernel_backend`) or torch on any device (:mod:`.torch_backend`).

Duplicates: a kept pixel marks the source pixels it agreed with as *fused* (by default the
pixels each agreeing depth was interpolated from, ``mark_radius``), and fused pixels are not
emitted again when their view becomes the reference (as COLMAP's fusion does). The only state
kept across references is that 1-bit-per-pixel mask of the views not yet processed; the maps are
held for a reference and its sources (plus one), so memory does not grow with the number of
views. ``voxel`` additionally merges the points falling in one voxel.
"""
from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ..depth.workspace import normal_path, views_with_depth
from ..errors import InputError, WorkspaceError
from ..scene.model import Scene
from ..stage import emit
from ..utils.device import resolve_device
from . import torch_backend
from .types import FusedPixels, FusedPoints, FusionSummary
from .config import FusionConfig
from .voxel import voxel_merge
from .workspace import MapCache, ViewBank


def fuse_scene(conf: FusionConfig, scene: Scene, root: str | Path, *, device: str | torch.device | None = "auto",
               chunk: int = 1 << 20, cache_size: int | None = None, dtype: torch.dtype = torch.float32,
               progress: Callable[..., Any] | None = None, threads: int | None = None,
               backend: str = "auto", parts_only: bool = False) -> tuple[FusedPoints, FusionSummary]:
    """Fuse the depth maps of ``scene`` stored under ``root`` into one cloud.

    ``chunk`` bounds the number of (pixel, source) pairs processed at once; ``cache_size`` the
    number of views kept in memory between references (default: ``num_src + 2``; the kernels
    hold at least a reference and its sources). ``progress`` gets stage "fusion" events: start,
    then an item per reference view (``points`` kept, ``seconds``); the stage sends the end. ``threads``: the CPU threads of
    the run (None: as they are). ``backend``: "kernels" (compiled, CPU), "torch" (any device) or
    "auto" (kernels on the CPU, torch elsewhere). Returns the points and a
    :class:`FusionSummary`; with ``parts_only`` the points as a list of parts in order (what
    :func:`.output.write_fused` streams without one more copy of the cloud; not with ``voxel``).
    The process-wide settings it changes are restored on return (see :func:`_run_settings`).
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
    if parts_only and conf.voxel:
        raise InputError("voxel merging needs the whole cloud", fix="call without parts_only")
    with _run_settings(threads if dev.type == "cpu" else None, backend == "kernels"):
        parts, summary, with_normals = _fuse_views(conf, scene, root, dev, chunk, cache_size, dtype, progress,
                                                   backend)
        if parts_only:
            points = parts or [FusedPoints.concatenate([], with_normals)]
        else:
            points = FusedPoints.concatenate(parts, with_normals)
            if conf.voxel:
                points = voxel_merge(points, conf.voxel)
    summary.points = len(points) if isinstance(points, FusedPoints) else sum(len(p) for p in points)
    summary.seconds = time.perf_counter() - t0
    return points, summary


@contextlib.contextmanager
def _run_settings(threads: int | None, kernels: bool):
    """Context: the process-wide settings of a run, each restored on exit. numpy's huge-page advice
    off (where the OS backs advised memory by compacting on the fault, the first touches of a large
    view bank stall); torch's CPU threads (with ``threads`` set, as numba's with ``kernels``); with
    ``kernels`` numba's threading-layer priority (read when numba starts its threads, so before
    numba's thread count) unless the environment sets one."""
    try:
        from numpy._core import multiarray
    except ImportError:  # numpy < 2
        from numpy.core import multiarray  # type: ignore[no-redef]
    with contextlib.ExitStack() as stack:
        if hasattr(multiarray, "_set_madvise_hugepage"):
            stack.callback(multiarray._set_madvise_hugepage, multiarray._set_madvise_hugepage(False))
        # restored last, and always: numba's OpenMP layer, when it starts, resets torch's thread count
        stack.callback(torch.set_num_threads, torch.get_num_threads())
        if threads is not None:
            torch.set_num_threads(max(1, int(threads)))
        if kernels:
            import numba

            from .kernels import THREADING_LAYER_PRIORITY

            if not {"NUMBA_THREADING_LAYER", "NUMBA_THREADING_LAYER_PRIORITY"} & set(os.environ):
                stack.callback(setattr, numba.config, "THREADING_LAYER_PRIORITY",
                               numba.config.THREADING_LAYER_PRIORITY)
                numba.config.THREADING_LAYER_PRIORITY = THREADING_LAYER_PRIORITY
            if threads is not None:
                stack.callback(numba.set_num_threads, numba.get_num_threads())
                numba.set_num_threads(min(max(1, int(threads)), numba.config.NUMBA_NUM_THREADS))
        yield


def _fuse_views(conf: FusionConfig, scene: Scene, root: Path, dev: torch.device, chunk: int,
                cache_size: int | None, dtype: torch.dtype, progress: Callable[..., Any] | None,
                backend: str) -> tuple[list[FusedPoints], FusionSummary, bool]:
    """:func:`fuse_scene` once its options are resolved: the points in parts (a reference's
    chunk each, no voxel merging), the summary so far, and whether the points have normals."""
    have = views_with_depth(scene, root)
    have_set = set(have)
    if not any(int(s) in have_set and int(s) != i for i in have for s, _ in scene.views[i].sources):
        raise WorkspaceError("no view lists a source view with a depth map, so nothing can be checked for "
                             "consistency", root / "scene.json",
                             "the scene needs source views (`mvsrecon prepare` computes them)")
    want_normals = all(normal_path(root, scene.views[i].name).is_file() for i in have)
    capacity = cache_size if cache_size else conf.num_src + 2
    if backend == "kernels":
        from . import kernel_backend

        np_dtype = np.float64 if dtype == torch.float64 else np.float32
        # a reference and its sources must be in the bank at once
        store = ViewBank(scene, root, have, slots=max(capacity, conf.num_src + 1), want_normals=want_normals,
                         source_min_confidence=conf.conf if conf.method == "static" else None,
                         max_spread=conf.max_spread, dtype=np_dtype)
    else:
        store = MapCache(scene, root, capacity=capacity, want_normals=want_normals, device=dev, dtype=dtype)
    marks = FusedPixels(scene)
    summary = FusionSummary(views_without_depth=len(scene.views) - len(have), device=str(dev), backend=backend)
    parts: list[FusedPoints] = []
    emit(progress, "fusion", "start", "views", total=len(have))
    counts = []
    for r in have:
        tv = time.perf_counter()
        view = scene.views[r]
        sources = [int(s) for s, _ in view.sources if int(s) in have_set and int(s) != r][:conf.num_src]
        counts.append(len(sources))
        part, (n_valid, n_conf, n_cand, kept_here) = (
            kernel_backend.fuse_reference(conf, scene, r, sources, store, marks, chunk) if backend == "kernels"
            else torch_backend.fuse_reference(conf, scene, r, sources, store, marks, dev, dtype, want_normals, chunk))
        parts += part
        marks.drop(r)
        summary.views += 1
        summary.pixels += n_valid
        summary.low_confidence += n_valid - n_conf
        summary.already_fused += n_conf - n_cand
        summary.inconsistent += n_cand - kept_here
        summary.kept += kept_here
        emit(progress, "fusion", "item", view.name, "done", points=kept_here, seconds=time.perf_counter() - tv)
    summary.peak_cache_bytes = store.peak_bytes
    possible = min(conf.num_src, len(have) - 1)
    summary.num_src, summary.fewest_sources = max(counts, default=0), min(counts, default=0)
    summary.short_views = sum(c < possible for c in counts)
    return parts, summary, want_normals
