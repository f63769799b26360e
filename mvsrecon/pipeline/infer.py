"""``mvsrecon infer``: import a workspace, prepare it if needed, run the depth stage.

``infer_workspace`` is what the CLI and ``mvsrecon run`` call: it accepts anything
:func:`mvsrecon.scene.importer.import_workspace` accepts, runs scene preparation (depth
ranges, view selection) when the imported scene lacks them, builds the estimator and calls
:func:`mvsrecon.depth.stage.run_depth`.
"""
from __future__ import annotations

from pathlib import Path

import torch

from ..depth.stage import DepthConfig, DepthSummary, run_depth
from ..scene.model import Scene
from ..scene.prepare import PrepareConfig, PrepareReport
from ..stage import Progress, emit
from .options import InferOptions, parse_shard


def needs_preparation(scene: Scene) -> bool:
    """True when some view lacks a depth range or ranked sources."""
    return any(v.depth_range is None or not v.sources for v in scene.views)


def load_scene_for_depth(workspace: str | Path, conf: PrepareConfig, progress: Progress | None = None
                         ) -> tuple[Scene, PrepareReport | None]:
    """The workspace as a Scene with depth ranges and ranked sources.

    Returns (scene, the preparation report, or None when the workspace already had them); the
    preparation reports as stage "prepare" (a step, then its warnings as messages).
    """
    from ..scene.importer import import_workspace
    from ..scene.prepare import prepare_scene

    scene = import_workspace(workspace)
    if not needs_preparation(scene):
        return scene, None
    step = "depth ranges and view selection"
    emit(progress, "prepare", "step", step, "begin")
    report = prepare_scene(scene, conf)
    emit(progress, "prepare", "step", step, "end")
    emit(progress, "prepare", "message",
         f"scene prepared: {len(report.views)} views, {report.pairs_scored} scored pairs", "info")
    for warning in report.warnings:
        emit(progress, "prepare", "message", warning, "warning")
    return scene, report


def infer_workspace(conf: DepthConfig, workspace: str | Path, out: str | Path | None = None, *,
                    prepare: PrepareConfig | None = None, options: InferOptions | None = None,
                    overwrite: bool = False, progress: Progress | None = None) -> DepthSummary:
    """Depth maps for every view of ``workspace`` into ``out`` (default: the workspace itself);
    ``prepare`` prepares a workspace without depth ranges or source views (default: its defaults).

    ``options.threads`` sets torch's thread count for the call only.
    """
    from ..depth.factory import make_estimator

    options = options or InferOptions()
    threads = torch.get_num_threads()
    if options.threads:
        torch.set_num_threads(options.threads)
    try:
        shard = parse_shard(options.shard)
        scene, _ = load_scene_for_depth(workspace, prepare or PrepareConfig(num_src=conf.num_src), progress)
        estimator = make_estimator(conf.estimator, device=options.device, weights=options.weights,
                                   autocast=options.autocast)
        out = Path(out) if out is not None else Path(workspace)
        return run_depth(conf, scene, out, estimator=estimator, overwrite=overwrite, shard=shard,
                         progress=progress)
    finally:
        torch.set_num_threads(threads)
