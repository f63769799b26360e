"""``mvsrecon infer``: import a workspace, prepare it if needed, run the depth stage.

``infer_workspace`` is what the CLI and ``mvsrecon run`` call: it accepts anything
:func:`mvsrecon.scene.importer.import_workspace` accepts, runs scene preparation (depth
ranges, view selection) when the imported scene lacks them, builds the estimator and calls
:func:`mvsrecon.depth.stage.run_depth`.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from ..depth.stage import STAGE as DEPTH, DepthConfig, DepthSummary, ViewExecutor, run_depth
from ..scene.model import Scene
from ..scene.prepare import PrepareConfig
from ..scene.stage import STAGE as PREPARE, PrepareSummary, stage_config as prepare_stage_config
from ..stage import Progress, Steps, check_stage, emit, write_marker
from ..utils.lock import folder_lock
from ..utils.ray_cluster import check_executor
from .checks import check_infer
from .options import InferOptions, parse_shard


def needs_preparation(scene: Scene) -> bool:
    """True when some view lacks a depth range or ranked sources."""
    return any(v.depth_range is None or not v.sources for v in scene.views)


def load_scene_for_depth(workspace: str | Path, conf: PrepareConfig, progress: Progress | None = None, *,
                         cache: str | Path | None = None, overwrite: bool = False
                         ) -> tuple[Scene, PrepareSummary | None]:
    """The workspace as a Scene with depth ranges and ranked sources, and the preparation's summary
    (None when the workspace already had them).

    With ``cache``, preparation is the "prepare" stage of that folder (``stage.json`` and the
    prepared ``scene.json``, hashed on ``conf`` and the workspace's model files): a rerun reads
    the prepared scene back, a changed ``conf`` is refused unless ``overwrite``. The scene is
    always the one read back from ``scene.json`` (an exact round trip), so a resumed run sees the
    same scene as an uninterrupted one.
    """
    from ..scene.importer import find_workspace, import_workspace
    from ..scene.io import load_scene_json, save_scene_json
    from ..scene.prepare import prepare_scene

    scene = import_workspace(workspace)
    if not needs_preparation(scene):
        return scene, None
    if cache is not None:
        cache = Path(cache)
        stage_conf = prepare_stage_config(conf, find_workspace(workspace))
        state = check_stage(cache, PREPARE, stage_conf, overwrite=overwrite)
        if state.done and (cache / "scene.json").is_file():
            summary = state.summary(PrepareSummary)
            emit(progress, PREPARE, "end", status="skipped", summary=summary)
            return load_scene_json(cache / "scene.json"), summary
    with Steps(progress, PREPARE) as steps:
        steps.begin("depth ranges and view selection")
        report = prepare_scene(scene, conf)
    for warning in report.warnings:
        emit(progress, PREPARE, "message", warning, "warning")
    summary = PrepareSummary(views=report.views, warnings=report.warnings, pairs_scored=report.pairs_scored,
                             times=steps.times)
    if cache is not None:
        save_scene_json(scene, cache / "scene.json")
        write_marker(cache, PREPARE, stage_conf, inputs={"workspace": Path(workspace).resolve()}, summary=summary)
        scene = load_scene_json(cache / "scene.json")
    emit(progress, PREPARE, "end", summary=summary)
    return scene, summary


def num_src_cap(num_src: int, scene: Scene) -> str | None:
    """The warning when ``--num-src`` asks for more sources than any view of ``scene`` ranks."""
    most = max((len(v.sources) for v in scene.views), default=0)
    if num_src <= most:
        return None
    return (f"--num-src {num_src}: no view ranks more than {most} source views (the scene has "
            f"{len(scene.views)} views), so each view uses at most {most}")


def make_executor(options: InferOptions, estimator: str) -> ViewExecutor | None:
    """The executor ``options.executor`` names for the concrete ``estimator`` (None: the depth
    stage's local default)."""
    check_executor(options.executor, options.ray_address)
    if options.executor == "local":
        return None
    from ..depth.ray_executor import EstimatorSpec, RayExecutor

    spec = EstimatorSpec(estimator, device=options.device, threads=options.threads or 1,
                         weights=options.weights, precision=options.precision)
    return RayExecutor(spec, address=options.ray_address)


@dataclass
class InferSummary:
    """What ``infer`` did: scene preparation (None when the workspace had ranges and sources) and
    the depth stage, each its stage's own summary."""

    prepare: PrepareSummary | None
    depth: DepthSummary


def infer_workspace(conf: DepthConfig, workspace: str | Path, out: str | Path | None = None, *,
                    prepare: PrepareConfig | None = None, options: InferOptions | None = None,
                    overwrite: bool = False, progress: Progress | None = None) -> InferSummary:
    """Depth maps for every view of ``workspace`` into ``out`` (default: the workspace itself).

    Every option is checked before any work (:func:`~mvsrecon.pipeline.checks.check_infer`), then
    ``out`` is held for this process while it works (another mvsrecon process on it is refused).
    A workspace without depth ranges or source views is prepared first with ``prepare`` (default:
    its defaults with ``conf.num_src``), as the cached stage ``OUT/prepare``. A ``conf.num_src``
    above what the views rank is said once, as a warning message. ``options.threads`` sets
    torch's thread count for the call only.
    """
    from ..depth.factory import make_estimator, resolve_estimator

    options = options or InferOptions()
    prepare = prepare or PrepareConfig(num_src=conf.num_src)
    check_infer(conf, workspace, out, prepare, options)
    shard = parse_shard(options.shard)
    out = Path(out) if out is not None else Path(workspace)
    threads = torch.get_num_threads()
    if options.threads:
        torch.set_num_threads(options.threads)
    try:
        executor = make_executor(options, resolve_estimator(conf.estimator))
        with folder_lock(out, shard):
            scene, prepared = load_scene_for_depth(workspace, prepare, progress, cache=out / "prepare",
                                                   overwrite=overwrite)
            cap = num_src_cap(conf.num_src, scene)
            if cap:
                emit(progress, DEPTH, "message", cap, "warning")
            # with Ray this estimator only gives the name and settings that the stage hashes (the workers
            # build their own): built on the CPU, as this machine may have no GPU, it costs one read of
            # the weights per stage, and keeps settings() the one definition of what is hashed
            estimator = make_estimator(conf.estimator, device=options.device if executor is None else "cpu",
                                       weights=options.weights, precision=options.precision)
            depth = run_depth(conf, scene, out, estimator=estimator, overwrite=overwrite, shard=shard,
                              executor=executor, progress=progress)
        return InferSummary(prepared, depth)
    finally:
        torch.set_num_threads(threads)
