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

from ..depth.stage import DepthConfig, DepthSummary, run_depth
from ..scene.model import Scene
from ..scene.prepare import PrepareReport
from ..stage import Progress, emit


@dataclass
class InferOptions:
    """Run options of the depth stage that do not change its outputs (not hashed)."""

    device: str = "auto"
    """auto, cpu or cuda."""
    threads: int | None = None
    """CPU threads for torch (None: torch's default, all cores)."""
    shard: tuple[int, int] | None = None
    """(i, n): process every n-th view starting at i."""
    weights: str | None = None
    """A checkpoint to use instead of the installed weights (MVSFormer only)."""
    autocast: str | None = None
    """bf16 or fp16 autocast for MVSFormer on CUDA (None: float32)."""


def needs_preparation(scene: Scene) -> bool:
    """True when some view lacks a depth range or ranked sources."""
    return any(v.depth_range is None or not v.sources for v in scene.views)


def load_scene_for_depth(workspace: str | Path, num_src: int, progress: Progress | None = None
                         ) -> tuple[Scene, PrepareReport | None]:
    """The workspace as a Scene with depth ranges and ranked sources.

    Returns (scene, the preparation report, or None when the workspace already had them); the
    preparation reports as stage "prepare" (a step, then its warnings as messages).
    """
    from ..scene.importer import import_workspace
    from ..scene.prepare import PrepareConfig, prepare_scene

    scene = import_workspace(workspace)
    if not needs_preparation(scene):
        return scene, None
    step = "depth ranges and view selection"
    emit(progress, "prepare", "step", step, "begin")
    report = prepare_scene(scene, PrepareConfig(num_src=num_src))
    emit(progress, "prepare", "step", step, "end")
    emit(progress, "prepare", "message",
         f"scene prepared: {len(report.views)} views, {report.pairs_scored} scored pairs", "info")
    for warning in report.warnings:
        emit(progress, "prepare", "message", warning, "warning")
    return scene, report


def infer_workspace(conf: DepthConfig, workspace: str | Path, out: str | Path | None = None, *,
                    options: InferOptions | None = None, overwrite: bool = False,
                    progress: Progress | None = None) -> DepthSummary:
    """Depth maps for every view of ``workspace`` into ``out`` (default: the workspace itself).

    ``options.threads`` sets torch's thread count for the call only.
    """
    from ..depth.factory import make_estimator

    options = options or InferOptions()
    threads = torch.get_num_threads()
    if options.threads:
        torch.set_num_threads(options.threads)
    try:
        scene, _ = load_scene_for_depth(workspace, conf.num_src, progress)
        estimator = make_estimator(conf.estimator, device=options.device, weights=options.weights,
                                   autocast=options.autocast)
        out = Path(out) if out is not None else Path(workspace)
        return run_depth(conf, scene, out, estimator=estimator, overwrite=overwrite, shard=options.shard,
                         progress=progress)
    finally:
        torch.set_num_threads(threads)
