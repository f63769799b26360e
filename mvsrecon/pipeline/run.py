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

from ..depth.stage import DepthSummary
from ..fusion import FusionSummary, run_fusion
from ..io.atomic import atomic_path
from ..io.vis import vis_path
from ..scene.stage import PrepareSummary
from ..sfm import SfMSummary, run_sfm
from ..stage import Progress
from ..utils.lock import folder_lock
from .checks import check_run
from .infer import infer_workspace
from .options import InferOptions, RunConfig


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
    """Run the stages up to ``until`` (sfm, infer or fuse) on the photos in ``images``.

    Every option is checked first (:func:`~mvsrecon.pipeline.checks.check_run`), so a bad one
    fails before anything is written; then ``out`` is held for this process (another mvsrecon
    process on it is refused) until the run ends.
    """
    options = options or InferOptions()
    check_run(conf, images, out, until, options)
    images, out = Path(images), Path(out)
    with folder_lock(out):
        return _run(conf, images, out, until, overwrite, options, progress)


def _run(conf: RunConfig, images: Path, out: Path, until: str, overwrite: bool, options: InferOptions,
         progress: Progress | None) -> RunSummary:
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
