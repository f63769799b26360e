"""``mvsrecon run IMAGES OUT``: SfM → scene preparation → depth → fusion, each stage cached.

Layout of OUT (each stage in its own folder with its own ``stage.json``)::

    OUT/stage.json, database.db, sparse/      the SfM stage (mvsrecon.sfm)
    OUT/dense/                                COLMAP dense workspace (undistorted images, PINHOLE model)
    OUT/dense/prepare/                        scene preparation (depth ranges, ranked sources)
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

from ..depth.stage import DepthConfig, DepthSummary
from ..errors import InputError
from ..fusion import FusionConfig, FusionSummary, run_fusion
from ..io.atomic import atomic_path
from ..io.vis import vis_path
from ..scene.prepare import PrepareConfig
from ..scene.stage import PrepareSummary
from ..sfm import SfMConfig, SfMSummary, run_sfm
from ..stage import Progress
from .infer import InferOptions, infer_workspace

UNTIL = ("sfm", "infer", "fuse")


@dataclass
class RunConfig:
    """The options of every stage of a run."""

    sfm: SfMConfig = field(default_factory=SfMConfig)
    prepare: PrepareConfig = field(default_factory=PrepareConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)


@dataclass
class RunSummary:
    """What a run did: each stage's own summary (None for a stage it did not reach), the seconds
    each stage took, and where the outputs are."""

    out: Path
    workspace: Path
    sfm: SfMSummary | None = None
    prepare: PrepareSummary | None = None
    depth: DepthSummary | None = None
    fusion: FusionSummary | None = None
    seconds: dict[str, float] = field(default_factory=dict)
    cloud: Path | None = None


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
                 overwrite: bool = False, options: InferOptions | None = None,
                 progress: Progress | None = None) -> RunSummary:
    """Run the stages up to ``until`` (sfm, infer or fuse) on the photos in ``images``."""
    if until not in UNTIL:
        raise InputError(f"unknown --until '{until}'", fix=f"use one of: {', '.join(UNTIL)}")
    images, out = Path(images), Path(out)
    if out.resolve() == images.resolve() or images.resolve() in out.resolve().parents:
        raise InputError("the output folder must not be the photo folder or inside it", out,
                         "choose an output folder outside the photos")
    options = options or InferOptions()
    dense = out / "dense"
    result = RunSummary(out=out, workspace=dense)

    t0 = time.perf_counter()
    result.sfm = run_sfm(conf.sfm, images, out, overwrite=overwrite, progress=progress)
    result.seconds["sfm"] = time.perf_counter() - t0
    if until == "sfm":
        return result

    t0 = time.perf_counter()
    inferred = infer_workspace(conf.depth, dense, dense, prepare=conf.prepare, options=options,
                               overwrite=overwrite, progress=progress)
    result.prepare, result.depth = inferred.prepare, inferred.depth
    result.seconds["depth"] = time.perf_counter() - t0
    if until == "infer":
        return result

    t0 = time.perf_counter()
    cloud = out / "fusion" / "fused.ply"
    result.fusion = run_fusion(conf.fusion, dense, cloud, overwrite=overwrite, device=options.device,
                               progress=progress)
    final = out / "fused.ply"
    for src, dst in ((cloud, final), (vis_path(cloud), vis_path(final))):
        publish_copy(src, dst)
    result.seconds["fusion"] = time.perf_counter() - t0
    result.cloud = final
    return result
