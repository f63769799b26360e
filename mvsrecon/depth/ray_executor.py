"""The depth stage's views on a Ray cluster (``--executor ray``): no shared disk needed.

Workers are Ray actors, each building its estimator once from an :class:`EstimatorSpec` (weights
are read once per worker, not once per view). The driver puts each image into Ray's object store
once, keeps up to ``in_flight`` views queued on every worker (the next view's images travel while
the current one runs, and a slow view never idles the others) and gets back the result arrays;
:func:`~mvsrecon.depth.stage.run_depth` writes them, so no worker ever sees the workspace.

A worker that dies mid-view (its process or its node lost) is replaced and the view given to the
next free worker, up to ``retries`` times; then the view fails with a message naming it, and the
other views go on (a rerun retries it). Ctrl-C or any error kills the actors, and disconnects from
Ray only when this executor connected. Joining the cluster and importing the optional Ray
(``pip install 'mvsrecon[ray]'``) is :mod:`mvsrecon.utils.ray_cluster`'s, shared with SfM.
"""
from __future__ import annotations

import collections
import os
import time
from dataclasses import dataclass, replace
from typing import Any, Iterator, Sequence

import numpy as np

from ..errors import EstimationError, InputError, MvsreconError
from ..utils.ray_cluster import check_reachable, import_ray, joined
from .base import DepthEstimator, DepthResult, ViewData
from .stage import ImageCache, ViewOutcome, ViewTask


@dataclass(frozen=True)
class EstimatorSpec:
    """What a worker needs to build the estimator itself (picklable, unlike a loaded model)."""

    name: str
    """A concrete estimator (``auto`` already resolved by the driver, so every worker runs the same)."""
    device: str = "auto"
    """auto (a GPU per worker when the cluster has GPUs), cpu, or cuda (one GPU per worker)."""
    threads: int = 1
    """CPUs a CPU worker reserves and the torch threads it runs on."""
    weights: str | None = None
    """A checkpoint path that exists on every node (default: each node's installed weights)."""
    precision: str = "auto"

    def build(self) -> DepthEstimator:
        """The estimator, built on the worker."""
        from .factory import make_estimator

        return make_estimator(self.name, device=self.device, weights=self.weights, precision=self.precision)


class Worker:
    """One actor's state: the estimator built from ``spec`` on :meth:`load`, then views on :meth:`estimate`."""

    def __init__(self, spec: EstimatorSpec):
        self.spec = spec
        self.estimator: DepthEstimator | None = None
        import ray

        self.id = f"{ray.util.get_node_ip_address()}:{os.getpid()}"
        """node ip:pid, what the progress line and the summary name the worker by."""

    def load(self) -> tuple[str, dict | None, str | None]:
        """(worker id, the estimator's settings, None), or (worker id, None, why it cannot be built)."""
        import torch

        torch.set_num_threads(self.spec.threads)
        try:
            self.estimator = self.spec.build()
        except MvsreconError as e:
            return self.id, None, str(e)
        return self.id, dict(self.estimator.settings()), None

    def estimate(self, task: ViewTask, cameras: list[tuple[np.ndarray, np.ndarray, str]],
                 *images: np.ndarray) -> tuple[DepthResult | None, str | None, float]:
        """(result, None, seconds) of ``task``, or (None, the EstimationError's message, seconds).
        ``cameras`` are (K, T, name) of the reference then its sources, ``images`` theirs."""
        views = [ViewData(image=img, K=K, T=T, name=name) for img, (K, T, name) in zip(images, cameras)]
        t0 = time.perf_counter()
        try:
            result = self.estimator.estimate(views[0], views[1:], task.depth_range)
        except EstimationError as e:
            return None, e.message, time.perf_counter() - t0
        return result, None, time.perf_counter() - t0


def _writable(result: DepthResult) -> DepthResult:
    """``result`` with its arrays copied out of the object store (Ray hands them back read-only)."""
    return replace(result, depth=np.array(result.depth), confidence=np.array(result.confidence),
                   normal=None if result.normal is None else np.array(result.normal))


class RayExecutor:
    """Runs view tasks on the workers of the Ray cluster at ``address`` (None: join the local
    instance, or start one, as ``ray.init()`` does), one worker per GPU or per ``spec.threads`` CPUs
    of the cluster, at most one per view."""

    def __init__(self, spec: EstimatorSpec, *, address: str | None = None, retries: int = 2, in_flight: int = 2,
                 start_timeout: float = 300.0):
        import_ray()  # the missing dependency is reported before any work
        if spec.threads < 1:
            raise InputError(f"--threads must be at least 1 (got {spec.threads})")
        check_reachable(address)
        self.spec, self.address = spec, address
        self.retries, self.in_flight, self.start_timeout = retries, max(1, in_flight), start_timeout

    def run(self, estimator: DepthEstimator, tasks: Sequence[ViewTask], images: ImageCache) -> Iterator[ViewOutcome]:
        if not tasks:
            return
        with joined(self.address) as ray:
            run = None
            try:
                run = _Run(ray, self, estimator.settings(), tasks, images)
                yield from run.outcomes()
            finally:
                if run is not None:
                    run.stop()


class _Run:
    """The driver's state for one call of :meth:`RayExecutor.run`."""

    def __init__(self, ray: Any, executor: RayExecutor, settings: dict, tasks: Sequence[ViewTask], images: ImageCache):
        self.ray, self.ex, self.settings, self.images = ray, executor, dict(settings), images
        self.queue: collections.deque[tuple[ViewTask, int]] = collections.deque((t, 0) for t in tasks)
        self.uses = collections.Counter(k for t in tasks for k in (t.index, *t.sources))
        self.refs: dict[int, Any] = {}  # image index -> object ref, while a pending view needs it
        self.ready: dict[Any, str] = {}  # actor -> worker id, once its estimator is built
        self.busy: dict[Any, int] = collections.Counter()  # actor -> views in flight
        self.pending: dict[Any, tuple[Any, ViewTask | None, int]] = {}  # ref -> (actor, task or None: load, tries)
        self.actors: list[Any] = []
        self.death = ""  # why the last worker died
        self.actor_class = ray.remote(Worker)
        self.workers = self._start_workers(len(tasks))
        self.replacements = self.workers * executor.retries

    def _start_workers(self, views: int) -> int:
        spec, resources = self.ex.spec, self.ray.cluster_resources()
        gpu = spec.device.startswith("cuda") or (spec.device == "auto" and resources.get("GPU", 0) >= 1)
        if gpu:
            self.options = {"num_gpus": 1, "num_cpus": spec.threads}
            self.spec = replace(spec, device="cuda")  # Ray gives each actor its GPU as cuda:0
            capacity = int(resources.get("GPU", 0))
            need = "a GPU"
        else:
            self.options = {"num_cpus": spec.threads}
            self.spec = replace(spec, device="cpu")
            capacity = int(resources.get("CPU", 0) // spec.threads)
            need = f"{spec.threads} CPU(s)"
        if capacity < 1:
            raise InputError(f"the Ray cluster has no room for one depth worker, which needs {need} "
                             f"(cluster resources: {resources})",
                             fix="add nodes with `ray start --address HEAD:PORT`, or lower --threads"
                                 + ("" if spec.device.startswith("cuda") else ", or use --device cpu"))
        if "OMP_WAIT_POLICY" in os.environ:  # the CLI's choice for torch's idle threads, on the workers too
            self.options["runtime_env"] = {"env_vars": {"OMP_WAIT_POLICY": os.environ["OMP_WAIT_POLICY"]}}
        n = min(views, capacity)
        for _ in range(n):
            self._start_worker()
        return n

    def _start_worker(self) -> None:
        actor = self.actor_class.options(**self.options).remote(self.spec)
        self.actors.append(actor)
        self.pending[actor.load.remote()] = (actor, None, 0)

    def _lose(self, actor: Any, error: Exception) -> None:
        """Forget a dead worker (its views are requeued by the caller) and start another if allowed."""
        self.death = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        if actor not in self.actors:
            return
        self.actors.remove(actor)
        self.ready.pop(actor, None)
        self.busy.pop(actor, None)
        self.ray.kill(actor, no_restart=True)
        if self.replacements > 0:
            self.replacements -= 1
            self._start_worker()

    def _image(self, k: int) -> Any:
        if k not in self.refs:
            self.refs[k] = self.ray.put(self.images.image(k))
        return self.refs[k]

    def _release(self, task: ViewTask) -> None:
        for k in (task.index, *task.sources):
            self.uses[k] -= 1
            if self.uses[k] == 0:
                self.refs.pop(k, None)  # the object store frees an image once no ref holds it

    def _dispatch(self) -> None:
        views = self.images.scene.views
        for actor in list(self.ready):
            while self.queue and self.busy[actor] < self.ex.in_flight:
                task, tries = self.queue.popleft()
                indices = [task.index, *task.sources]
                cameras = [(views[k].K, views[k].T, views[k].name) for k in indices]
                ref = actor.estimate.remote(task, cameras, *(self._image(k) for k in indices))
                self.pending[ref] = (actor, task, tries)
                self.busy[actor] += 1

    def outcomes(self) -> Iterator[ViewOutcome]:
        idle_since = time.perf_counter()
        while self.queue or any(task is not None for _, task, _ in self.pending.values()):
            self._dispatch()
            if self.ready:
                idle_since = time.perf_counter()
            elif time.perf_counter() - idle_since > self.ex.start_timeout:
                raise InputError(f"no Ray worker could start in {self.ex.start_timeout:.0f} s "
                                 f"({len(self.queue)} view(s) waiting)",
                                 fix="check the cluster's free resources with `ray status`")
            if not self.pending:
                raise EstimationError(f"every Ray worker died and the {self.workers * self.ex.retries} "
                                      f"replacements are used up; {len(self.queue)} view(s) not done; the last "
                                      f"death: {self.death}",
                                      fix="every node needs the same mvsrecon version installed; the workers' logs "
                                          "(`ray logs`) say more; rerun the same command to resume")
            done, _ = self.ray.wait(list(self.pending), num_returns=1, timeout=1.0)
            for ref in done:
                actor, task, tries = self.pending.pop(ref)
                if task is None:
                    self._loaded(actor, ref)
                    continue
                if actor in self.ready:
                    self.busy[actor] -= 1
                try:
                    result, error, seconds = self.ray.get(ref)
                except (self.ray.exceptions.RayActorError, self.ray.exceptions.ObjectLostError) as e:
                    # the worker's process or node is gone (a result lost with its node too)
                    self._lose(actor, e)
                    if tries < self.ex.retries:
                        self.queue.appendleft((task, tries + 1))
                        continue
                    self._release(task)
                    yield ViewOutcome(task, error=f"view {task.name}: its Ray worker died on each of "
                                      f"{tries + 1} tries ({type(e).__name__}); a worker running out of memory "
                                      f"is the usual cause")
                    continue
                self._release(task)
                extra: dict[str, Any] = {"worker": self.ready[actor]}
                if tries:
                    extra["retries"] = tries
                yield ViewOutcome(task, None if result is None else _writable(result), error, seconds, extra)

    def _loaded(self, actor: Any, ref: Any) -> None:
        try:
            worker, settings, error = self.ray.get(ref)
        except self.ray.exceptions.RayActorError as e:  # e.g. a node that cannot import mvsrecon
            self._lose(actor, e)
            return
        if error is not None:
            raise InputError(f"Ray worker {worker} cannot build the {self.spec.name} estimator: {error}",
                             fix="every node needs mvsrecon, its dependencies and, for MVSFormer, the weights "
                                 "(`mvsrecon weights download` or `import` there, or --weights PATH present on every node)")
        if settings != self.settings:
            raise InputError(f"Ray worker {worker} builds the {self.spec.name} estimator with other settings than "
                             f"this machine's (other weights or another mvsrecon version?): {settings} vs "
                             f"{self.settings}",
                             fix="install the same mvsrecon version and weights on every node")
        self.ready[actor] = worker

    def stop(self) -> None:
        """Kill every worker (Ctrl-C, an error, or the end): nothing keeps running on the cluster."""
        for actor in self.actors:
            self.ray.kill(actor, no_restart=True)
        self.actors.clear()
        self.pending.clear()
        self.refs.clear()
