"""``mvsrecon infer``: import a workspace, prepare it if needed, run the depth stage.

``infer_workspace`` is what the CLI and ``mvsrecon run`` call: it accepts anything
:func:`mvsrecon.scene.importer.import_workspace` accepts, runs scene preparation (depth
ranges, view selection) when the imported scene lacks them, builds the estimator and calls
:func:`mvsrecon.pipeline.depth_stage.run_depth`.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch

from ..scene.model import Scene
from .depth_stage import DepthConfig, run_depth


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


def needs_preparation(scene: Scene, num_src: int) -> bool:
    """True when some view lacks a depth range or has fewer ranked sources than it could."""
    return any(v.depth_range is None or not v.sources for v in scene.views) or (
        scene.points is not None and any(len(v.sources) < min(num_src, len(scene.views) - 1) for v in scene.views))


def load_scene_for_depth(workspace: str | Path, num_src: int) -> tuple[Scene, dict[str, Any] | None]:
    """The workspace as a Scene with depth ranges and ``num_src`` sources per view.

    Returns (scene, preparation report or None when the workspace already had them).
    """
    from ..scene.importer import import_workspace
    from ..scene.prepare import PrepareConfig, prepare_scene

    scene = import_workspace(workspace)
    if not needs_preparation(scene, num_src):
        return scene, None
    report = prepare_scene(scene, PrepareConfig(num_src=num_src))
    return scene, report.to_dict()


def infer_workspace(conf: DepthConfig, workspace: str | Path, out: str | Path | None = None, *,
                    options: InferOptions | None = None, overwrite: bool = False,
                    progress: Callable[..., Any] | None = None) -> Path:
    """Depth maps for every view of ``workspace`` into ``out`` (default: the workspace itself)."""
    from ..depth.factory import make_estimator

    options = options or InferOptions()
    if options.threads:
        torch.set_num_threads(options.threads)
    scene, report = load_scene_for_depth(workspace, conf.num_src)
    if progress and report is not None:
        progress("prepared", report=report)
    estimator = make_estimator(conf.estimator, device=options.device, weights=options.weights,
                               autocast=options.autocast)
    out = Path(out) if out is not None else Path(workspace)
    return run_depth(conf, scene, out, estimator=estimator, overwrite=overwrite, shard=options.shard,
                     progress=progress)
