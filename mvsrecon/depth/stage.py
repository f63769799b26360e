"""The depth stage: one depth estimator over every view of a scene, cached per view, resumable.

``run_depth(conf, scene, out, estimator=...)`` fills the depth workspace ``out`` (layout in
:mod:`.workspace`): ``scene.json`` first, then per view its maps and last its record, so a view
counts as done only when its record matches the stage config and every file still has the
recorded checksum (a file left corrupt by a crash is detected and the view redone); when every
view is settled, the COLMAP ``stereo/`` export and the stage marker. Views are independent:
``shard=(i, n)`` processes every n-th view, so n machines can share one output folder.
"""
from __future__ import annotations

import ctypes
import json
import queue
import sys
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator, Protocol, Sequence

import numpy as np
import torch

from ..config import config_hash, to_dict
from ..errors import EstimationError, InputError
from ..geometry.warp import resize_intrinsics
from ..scene.model import Scene, View
from ..stage import Progress, check_stage, emit, marker_path, write_marker
from . import workspace
from .config import DepthConfig
from .base import DepthEstimator, DepthResult, ViewData

STAGE = "depth"


@dataclass
class DepthSummary:
    """What one call of :func:`run_depth` did; the stage marker's summary."""

    out: Path
    estimator: str
    """The estimator that ran (``auto`` resolved)."""
    settings: dict[str, Any]
    """Its settings, hashed with the config."""
    views: int = 0
    """Views in the scene."""
    depth_maps: int = 0
    """Views known to have a finished depth map: this call's, or every usable view once complete."""
    computed: dict[str, float] = field(default_factory=dict)
    """Views computed by this call, with their seconds."""
    reused: list[str] = field(default_factory=list)
    """Views whose finished outputs were kept."""
    skipped: dict[str, str] = field(default_factory=dict)
    """Views that cannot get a depth map, with the reason."""
    failed: dict[str, str] = field(default_factory=dict)
    """Views whose estimation failed, with the error."""
    workers: dict[str, dict[str, float]] = field(default_factory=dict)
    """Per worker that computed views (the Ray executor's node ip:pid; none locally): views and seconds."""
    seconds: float = 0.0
    complete: bool = False
    """Every usable view has its depth map (the marker is written)."""


# ----------------------------------------------------------------------------- images


def scaled_camera(view: View, max_size: int | None) -> tuple[int, int, np.ndarray]:
    """(width, height, K) of ``view`` after capping its longer side at ``max_size``.

    Scaling maps pixel centres ``x -> s (x + 0.5) - 0.5`` (top-left pixel centre at 0), so
    ``fx, fy`` scale by ``s`` and ``c -> s (c + 0.5) - 0.5``. Sizes round to the nearest pixel and
    ``s`` is the per-axis ratio of the new to the old size.
    """
    w, h = view.width, view.height
    if not max_size or max(w, h) <= max_size:
        return w, h, view.K.copy()
    s = max_size / max(w, h)
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    return nw, nh, resize_intrinsics(torch.from_numpy(view.K), (w, h), (nw, nh)).numpy()


def scale_scene(scene: Scene, max_size: int | None) -> Scene:
    """A copy of ``scene`` with sizes and K capped at ``max_size``."""
    views = []
    for v in scene.views:
        w, h, K = scaled_camera(v, max_size)
        views.append(replace(v, width=w, height=h, K=K, sources=list(v.sources)))
    return Scene(views=views, points=scene.points, point_colors=scene.point_colors, root=scene.root)


class ImageCache:
    """Loads view images on demand, resized to the stage's sizes, keeping at most ``capacity``
    (memory bounded whatever the number of views). Safe to share between threads."""

    def __init__(self, scene: Scene, capacity: int = 24):
        self.scene = scene
        self.capacity = max(1, capacity)
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()

    def image(self, index: int) -> np.ndarray:
        """(H,W,3) uint8 RGB of view ``index`` at its scene size."""
        with self._lock:
            return self._image(index)

    def _image(self, index: int) -> np.ndarray:
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        from ..io.images import read_image

        view = self.scene.views[index]
        img = read_image(view.image_path)
        if img.shape[:2] != (view.height, view.width):
            import cv2

            img = cv2.resize(img, (view.width, view.height), interpolation=cv2.INTER_AREA)
        self._cache[index] = img
        while len(self._cache) > self.capacity:
            self._cache.popitem(last=False)
        return img

    def view_data(self, index: int) -> ViewData:
        view = self.scene.views[index]
        return ViewData(image=self.image(index), K=view.K, T=view.T, name=view.name)


# ----------------------------------------------------------------------------- one view


def sanitize(result: DepthResult, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(depth, confidence, normal) of an estimator's result as written: non-finite values -> 0,
    depth <= 0 invalid, confidence clamped to [0, 1] and 0 where invalid, normals from the depth
    (through ``K``) when the estimator gives none."""
    depth = np.nan_to_num(np.asarray(result.depth, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    depth[depth < 0] = 0
    conf = np.clip(np.nan_to_num(np.asarray(result.confidence, np.float32), nan=0.0), 0.0, 1.0)
    conf[depth <= 0] = 0
    if result.normal is None:
        from ..geometry.normals import normals_from_depth

        return depth, conf, normals_from_depth(torch.from_numpy(depth), torch.from_numpy(K.astype(np.float32))).numpy()
    normal = np.nan_to_num(np.asarray(result.normal, np.float32), nan=0.0)
    normal[depth <= 0] = 0
    return depth, conf, normal


def unusable(view: View) -> str | None:
    """Why a view cannot get a depth map (no sources, no depth range), or None."""
    if not view.sources:
        return "no usable source views"
    if view.depth_range is None:
        return "no depth range"
    near, far = view.depth_range
    if not (np.isfinite(near) and np.isfinite(far)) or near <= 0 or far <= near:
        return f"invalid depth range {near:.4g}..{far:.4g}"
    return None


def _jsonable_info(info: dict) -> dict:
    try:
        json.dumps(info)
        return info
    except TypeError:
        return {k: (v if isinstance(v, (int, float, str, bool, type(None), list)) else str(v))
                for k, v in info.items()}


# ----------------------------------------------------------------------------- executors


@dataclass(frozen=True)
class ViewTask:
    """One view to estimate: its index in the (scaled) scene, its name, the indices of the sources
    it uses (best first) and its depth range."""

    index: int
    name: str
    sources: list[int]
    depth_range: tuple[float, float]


@dataclass
class ViewOutcome:
    """What became of a :class:`ViewTask`: the estimator's ``result``, or the ``error`` message of an
    :class:`~mvsrecon.errors.EstimationError`; ``seconds`` of estimation; ``extra`` facts for the
    progress line (e.g. which worker ran it)."""

    task: ViewTask
    result: DepthResult | None = None
    error: str | None = None
    seconds: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


class ViewExecutor(Protocol):
    """Runs the depth stage's view tasks somewhere and yields their outcomes as they finish (in
    any order). The stage writes every outcome itself, so an executor never touches the workspace."""

    def run(self, estimator: DepthEstimator, tasks: Sequence[ViewTask], images: ImageCache) -> Iterator[ViewOutcome]:
        ...


class _Failed:
    """An exception raised in a pipeline thread, carried to the caller's thread."""

    def __init__(self, error: BaseException):
        self.error = error


class _Cancelled(BaseException):
    """Raised inside the estimate thread to stop it between two Python steps."""


STOP_WAIT = 1.0
"""Seconds a stopped :class:`LocalExecutor` waits for its threads. A view stuck in one long native
call (which no Python exception interrupts) is left to finish in its daemon thread, unwritten."""


class _Quiet:
    """A ``sys.unraisablehook`` or ``threading.excepthook`` that drops :class:`_Cancelled` and
    passes everything else on.

    An asynchronous exception lands wherever the thread runs Python next: in a finaliser
    (``__del__``, a weakref callback) it is printed as "Exception ignored in ..." and swallowed;
    after the thread's function returned, as "Exception ignored in thread started by ..." or
    "Exception in thread ...". None of them is an error: the stop was asked for."""

    def __init__(self, previous: Any):
        self.previous = previous

    def __call__(self, info: Any) -> None:
        if not (info.exc_type is _Cancelled or isinstance(info.exc_value, _Cancelled)):
            self.previous(info)


def _cancel(thread: threading.Thread) -> None:
    """Raise :class:`_Cancelled` in ``thread`` at its next Python step, silently wherever it lands."""
    if not isinstance(sys.unraisablehook, _Quiet):
        sys.unraisablehook = _Quiet(sys.unraisablehook)
    if not isinstance(threading.excepthook, _Quiet):
        threading.excepthook = _Quiet(threading.excepthook)
    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread.ident), ctypes.py_object(_Cancelled))


_END = object()


def _put(q: queue.Queue, item: Any, stop: threading.Event) -> bool:
    """Put ``item`` into ``q``, waiting for room until ``stop`` is set; False when stopped."""
    while not stop.is_set():
        try:
            q.put(item, timeout=0.05)
            return True
        except queue.Full:
            pass
    return False


def _get(q: queue.Queue, stop: threading.Event) -> Any:
    """The next item of ``q``, or ``_END`` once ``stop`` is set."""
    while not stop.is_set():
        try:
            return q.get(timeout=0.05)
        except queue.Empty:
            pass
    return _END


class LocalExecutor:
    """The views one after the other in this process, with ``estimator``, as a three-step pipeline.

    A loader thread reads and decodes the images of up to ``prefetch`` views ahead (and runs the
    estimator's optional ``prefetch(ref, sources) -> (ref, sources)``, e.g. resizing and pinning
    them, off the estimate's path); an estimate thread runs the views in order; the caller writes
    each outcome while the next view is estimated. At most one finished view waits to be written,
    so memory stays bounded. When the caller stops iterating or anything raises, both threads
    stop (the estimate thread between two Python steps of the view it is on) and the error
    reaches the caller.
    """

    def __init__(self, prefetch: int = 1):
        self.prefetch = max(1, prefetch)

    def run(self, estimator: DepthEstimator, tasks: Sequence[ViewTask], images: ImageCache) -> Iterator[ViewOutcome]:
        stop = threading.Event()
        ahead = threading.Semaphore(self.prefetch)  # views loaded and not yet taken by the estimate thread
        loaded: queue.Queue = queue.Queue()  # (task, ref, sources) | (task, EstimationError) | _Failed | _END
        done: queue.Queue = queue.Queue(maxsize=1)  # ViewOutcome | _Failed | _END
        stage_inputs = getattr(estimator, "prefetch", None)
        guard, running = threading.Lock(), [False]  # running: the estimate thread is inside a view

        def load() -> None:
            try:
                for task in tasks:
                    while not ahead.acquire(timeout=0.05):
                        if stop.is_set():
                            return
                    try:
                        ref = images.view_data(task.index)
                        sources: Sequence[ViewData] = [images.view_data(s) for s in task.sources]
                        if stage_inputs is not None:
                            ref, sources = stage_inputs(ref, sources)
                        loaded.put((task, ref, sources))
                    except EstimationError as e:
                        loaded.put((task, e))
                    ref = sources = None  # the queue holds them now
                loaded.put(_END)
            except BaseException as e:  # noqa: BLE001 - carried to the caller's thread
                loaded.put(_Failed(e))

        def estimate() -> None:
            try:
                while (item := _get(loaded, stop)) is not _END:
                    ahead.release()
                    if isinstance(item, _Failed):
                        _put(done, item, stop)
                        return
                    task, t0 = item[0], time.perf_counter()
                    try:
                        if isinstance(item[1], EstimationError):
                            raise item[1]
                        with guard:
                            running[0] = True
                        outcome = ViewOutcome(task, estimator.estimate(item[1], item[2], task.depth_range))
                    except EstimationError as e:
                        outcome = ViewOutcome(task, error=e.message)
                    finally:
                        with guard:
                            running[0] = False
                    outcome.seconds = time.perf_counter() - t0
                    del item
                    if not _put(done, outcome, stop):
                        return
                _put(done, _END, stop)
            except _Cancelled:
                pass
            except BaseException as e:  # noqa: BLE001 - carried to the caller's thread
                try:
                    _put(done, _Failed(e), stop)
                except _Cancelled:  # the stop landed while the error was being handed over
                    pass

        threads = [threading.Thread(target=load, name="mvsrecon-depth-load", daemon=True),
                   threading.Thread(target=estimate, name="mvsrecon-depth-estimate", daemon=True)]
        for t in threads:
            t.start()
        try:
            while (item := done.get()) is not _END:
                if isinstance(item, _Failed):
                    raise item.error
                yield item
        finally:
            stop.set()
            # mid-view (the caller stopped, or Ctrl-C): interrupt the view between two Python steps,
            # again while it runs on (a finaliser it was in swallowed the exception), but not for long
            deadline = time.monotonic() + STOP_WAIT
            while threads[1].is_alive() and time.monotonic() < deadline:
                with guard:
                    if running[0]:
                        _cancel(threads[1])
                threads[1].join(timeout=0.05)
            threads[0].join(timeout=max(0.0, deadline - time.monotonic()))


# ----------------------------------------------------------------------------- the stage


def _resolve_shard(shard: tuple[int, int] | None) -> tuple[int, int]:
    if shard is None:
        return 0, 1
    i, n = shard
    if n < 1 or not 0 <= i < n:
        raise InputError(f"invalid shard {i}/{n}", fix="use --shard i/n with 0 <= i < n, e.g. --shard 0/4")
    return i, n


def stage_config(conf: DepthConfig, estimator: DepthEstimator) -> dict[str, Any]:
    """What the marker and every view record hash: the options with ``auto`` resolved to the
    estimator that runs (so auto and its choice are the same stage), and that estimator's settings."""
    return {"depth": to_dict(replace(conf, estimator=estimator.name)), "settings": dict(estimator.settings())}


def run_depth(conf: DepthConfig, scene: Scene, out: str | Path, *, estimator: DepthEstimator,
              overwrite: bool = False, shard: tuple[int, int] | None = None, cache_size: int = 24,
              executor: ViewExecutor | None = None, progress: Progress | None = None) -> DepthSummary:
    """Estimate depth for every view of ``scene`` with its first ``num_src`` sources into ``out``.

    ``estimator`` is already built (see :func:`mvsrecon.depth.factory.make_estimator`); its name
    and settings are hashed with ``conf``, so a rerun with another estimator or other settings is
    refused unless ``overwrite``. ``executor`` runs the views (default :class:`LocalExecutor`: in
    this process, one after the other); this function alone writes the workspace. A rerun of a
    finished stage checks every view's files against its record and redoes those that changed.
    ``progress`` gets stage "depth" events: start, an item per view
    of this shard (done with ``seconds``, reused, skipped or failed with ``reason``), end.
    """
    out = Path(out)
    conf.validate()
    i_shard, n_shard = _resolve_shard(shard)
    sconf = stage_config(conf, estimator)
    state = check_stage(out, STAGE, sconf, overwrite=overwrite)
    summary = DepthSummary(out=out, estimator=estimator.name, settings=sconf["settings"], views=len(scene.views))
    stage_hash = config_hash(sconf)
    if state.done:
        usable = [v.name for v in scene.views if not unusable(v)]
        broken = [name for name in usable if not workspace.view_is_done(out, name, stage_hash)]
        if not broken:
            summary.skipped = {v.name: unusable(v) for v in scene.views if unusable(v)}
            summary.reused, summary.depth_maps, summary.complete = usable, len(usable), True
            emit(progress, STAGE, "end", status="skipped", summary=summary)
            return summary
        # the marker vouches for files that changed since: withdraw it, redo those views
        emit(progress, STAGE, "message", f"{len(broken)} finished view(s) no longer match their checksums "
             f"and are redone: {', '.join(broken[:5])}{' …' if len(broken) > 5 else ''}", "warning")
        marker_path(out).unlink(missing_ok=True)
    scaled = scale_scene(scene, conf.max_size)
    workspace.write_scene(out, scaled)
    cache = ImageCache(scaled, capacity=cache_size)
    mine = [k for k in range(len(scaled.views)) if k % n_shard == i_shard]
    t_start = time.perf_counter()
    emit(progress, STAGE, "start", "views", total=len(mine), estimator=estimator.name)
    tasks: list[ViewTask] = []
    for k in mine:
        view = scaled.views[k]
        if not overwrite and workspace.view_is_done(out, view.name, stage_hash):
            summary.reused.append(view.name)
            emit(progress, STAGE, "item", view.name, "reused")
            continue
        reason = unusable(view)
        if reason:
            summary.skipped[view.name] = reason
            emit(progress, STAGE, "item", view.name, "skipped", reason=reason)
            continue
        tasks.append(ViewTask(k, view.name, [s for s, _ in view.sources[:conf.num_src]], tuple(view.depth_range)))
    for outcome in (executor or LocalExecutor()).run(estimator, tasks, cache):
        task, view = outcome.task, scaled.views[outcome.task.index]
        if outcome.error is not None:
            summary.failed[view.name] = outcome.error
            emit(progress, STAGE, "item", view.name, "failed", reason=outcome.error)
            continue
        record = {
            "view": view.name, "config_hash": stage_hash, "estimator": estimator.name,
            "settings": summary.settings, "depth_range": list(view.depth_range),
            "sources": [scaled.views[s].name for s in task.sources], "seconds": round(outcome.seconds, 3),
            "size": [view.width, view.height], "info": _jsonable_info(outcome.result.info),
        }
        workspace.write_view(out, view, *sanitize(outcome.result, view.K), record)
        summary.computed[view.name] = outcome.seconds
        if "worker" in outcome.extra:
            ran = summary.workers.setdefault(outcome.extra["worker"], {"views": 0, "seconds": 0.0})
            ran["views"], ran["seconds"] = ran["views"] + 1, round(ran["seconds"] + outcome.seconds, 3)
        emit(progress, STAGE, "item", view.name, "done", seconds=outcome.seconds, **outcome.extra)
    summary.seconds = time.perf_counter() - t_start
    # the marker vouches for the whole stage, so it is written only when every view is settled
    usable = [v.name for v in scaled.views if not unusable(v)]
    summary.depth_maps = len(summary.computed) + len(summary.reused)
    if usable and all(workspace.view_is_done(out, name, stage_hash) for name in usable):
        workspace.write_colmap_workspace(out, scaled, usable, conf.num_src, cache.image)
        summary.skipped = {v.name: unusable(v) for v in scaled.views if unusable(v)}
        summary.depth_maps, summary.complete = len(usable), True
        write_marker(out, STAGE, sconf, inputs={"scene": scene.root or ""}, summary=summary)
    emit(progress, STAGE, "end", summary=summary)
    return summary
