"""``mvsrecon run IMAGES OUT``: SfM → scene preparation → depth → fusion, each stage cached.

Layout of OUT (each stage in its own folder with its own ``stage.json``)::

    OUT/stage.json, database.db, sparse/      the SfM stage (mvsrecon.pipeline.sfm_stage)
    OUT/dense/                                COLMAP dense workspace (undistorted images, PINHOLE model)
    OUT/dense/stage.json, depth/, stereo/...  the depth stage fills the same workspace
    OUT/fusion/fused.ply(.vis, .stage.json)   the fusion stage
    OUT/fused.ply, OUT/fused.ply.vis          copies of the final cloud

Every stage skips when its marker matches, resumes when it is unfinished, and refuses a changed
config unless ``overwrite``; so running the same command again after Ctrl-C or ``kill -9``
continues where it stopped and ends with the same cloud.
"""
from __future__ import annotations

import filecmp
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from ..errors import InputError
from ..io.atomic import atomic_path
from ..depth.stage import DepthConfig
from .infer import InferOptions, infer_workspace
from ..stage import read_marker

UNTIL = ("sfm", "infer", "fuse")


@dataclass
class RunConfig:
    """The options of every stage of a run."""

    sfm: Any = None
    """mvsrecon.sfm.SfMConfig (default options when None)."""
    depth: DepthConfig = field(default_factory=DepthConfig)
    fusion: Any = None
    """mvsrecon.fusion.FusionConfig (default options, with num_sources = depth.num_src, when None)."""


@dataclass
class RunResult:
    """What a run produced, for the final summary."""

    out: Path
    registered: int = 0
    images: int = 0
    depth_maps: int = 0
    points: int = 0
    estimator: str = ""
    seconds: dict[str, float] = field(default_factory=dict)
    cloud: Path | None = None
    workspace: Path | None = None
    warnings: list[str] = field(default_factory=list)


def publish_copy(src: Path, dst: Path) -> bool:
    """Copy ``src`` to ``dst`` atomically unless ``dst`` already holds the same bytes (a resumed
    or repeated run leaves it, and its modification time, alone). Returns True when it copied;
    a missing ``src`` copies nothing."""
    if not src.is_file() or (dst.is_file() and filecmp.cmp(src, dst, shallow=False)):
        return False
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)
    return True


def run_pipeline(conf: RunConfig, images: str | Path, out: str | Path, *, until: str = "fuse",
                 overwrite: bool = False, options: InferOptions | None = None, console=None,
                 depth_progress: Callable[..., Any] | None = None,
                 fusion_progress: Callable[..., Any] | None = None) -> RunResult:
    """Run the stages up to ``until`` (sfm, infer or fuse) on the photos in ``images``."""
    from ..fusion import FusionConfig, run_fusion
    from ..io.vis import vis_path
    from ..sfm import SfMConfig
    from .sfm_stage import run_sfm

    if until not in UNTIL:
        raise InputError(f"unknown --until '{until}'", fix=f"use one of: {', '.join(UNTIL)}")
    images, out = Path(images), Path(out)
    if out.resolve() == images.resolve() or images.resolve() in out.resolve().parents:
        raise InputError("the output folder must not be the photo folder or inside it", out,
                         "choose an output folder outside the photos")
    options = options or InferOptions()
    sfm_conf = conf.sfm or SfMConfig()
    if options.threads:
        sfm_conf.num_threads = options.threads
    result = RunResult(out=out)

    t0 = time.perf_counter()
    run_sfm(sfm_conf, images, out, overwrite=overwrite, console=console)
    result.seconds["sfm"] = time.perf_counter() - t0
    sfm_summary = (read_marker(out) or {}).get("summary", {})
    result.registered = int(sfm_summary.get("registered", 0))
    result.images = int(sfm_summary.get("images", 0))
    result.warnings += sfm_summary.get("warnings", [])
    result.workspace = out / "dense"
    if until == "sfm":
        return result

    t0 = time.perf_counter()
    dense = out / "dense"
    depth = infer_workspace(conf.depth, dense, dense, options=options, overwrite=overwrite, progress=depth_progress)
    result.seconds["depth"] = time.perf_counter() - t0
    result.estimator, result.depth_maps = depth.estimator, depth.depth_maps
    if until == "infer":
        return result

    t0 = time.perf_counter()
    fusion_conf = conf.fusion or FusionConfig(num_sources=conf.depth.num_src)
    cloud = out / "fusion" / "fused.ply"
    fused = run_fusion(fusion_conf, dense, cloud, overwrite=overwrite, device=options.device,
                       progress=fusion_progress)
    final = out / "fused.ply"
    for src, dst in ((cloud, final), (vis_path(cloud), vis_path(final))):
        publish_copy(src, dst)
    result.seconds["fusion"] = time.perf_counter() - t0
    result.points = fused.points
    result.warnings += fused.warnings
    result.cloud = final
    return result
