"""The fusion stage: ``run_fusion(conf, workspace, out) -> Path`` with a ``stage.json`` marker.

The stage folder is the folder of ``out`` (default ``WORKSPACE/fusion/fused.ply``). Its
``stage.json`` records the fusion config, the output file name and the depth stage's config
hash; a rerun with the same of all three is skipped, a different one is refused unless
``overwrite``. The cloud and its ``.vis`` are written atomically, the marker last.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from ..config import to_dict
from ..errors import WorkspaceError
from ..stage import check_stage, read_marker, write_marker
from .core import FusionConfig, fuse_scene
from .output import vis_path, write_fused
from .workspace import load_scene

STAGE = "fusion"


def default_output(workspace: str | Path) -> Path:
    return Path(workspace) / "fusion" / "fused.ply"


def stage_config(conf: FusionConfig, workspace: Path, out: Path) -> dict[str, Any]:
    """What the marker hashes: the fusion options, the output name and the depth maps' config."""
    depth_marker = read_marker(workspace) or {}
    return {"fusion": to_dict(conf), "output": out.name, "depth_stage": depth_marker.get("config_hash")}


def run_fusion(conf: FusionConfig, workspace: str | Path, out: str | Path | None = None, *,
               overwrite: bool = False, device: str | None = "auto", chunk: int = 1 << 20,
               cache_size: int | None = None, progress: Callable[..., Any] | None = None,
               threads: int | None = None, backend: str = "auto") -> Path:
    """Fuse the depth maps of ``workspace`` into the binary PLY ``out`` (and ``out.vis``).

    Returns the path of the cloud. The run's summary is in ``out.parent/stage.json``
    (``summary``); ``progress(event, **info)`` receives "start", "view", "end" and, when the
    stage is skipped, "skipped" (with the previous marker). ``device``, ``threads`` and
    ``backend`` choose where and how the work runs (see :func:`fuse_scene`), not the result,
    so they are not part of the stage config.
    """
    conf.validate()
    workspace = Path(workspace)
    out = Path(out) if out is not None else default_output(workspace)
    scene = load_scene(workspace)
    stage_dir = out.parent
    marker = read_marker(stage_dir)
    if marker is not None and marker.get("stage") != STAGE:
        raise WorkspaceError(f"the output folder holds the '{marker.get('stage')}' stage; fusion would overwrite "
                             "its marker", stage_dir,
                             f"write the cloud into its own folder, e.g. --out {default_output(workspace)}")
    sconf = stage_config(conf, workspace, out)
    state = check_stage(stage_dir, STAGE, sconf, overwrite=overwrite)
    if state.done and out.is_file() and vis_path(out).is_file():
        if progress:
            progress("skipped", marker=state.previous)
        return out
    # without voxel merging the cloud is written part by part, never copied whole
    points, summary = fuse_scene(conf, scene, workspace, device=device, chunk=chunk, cache_size=cache_size,
                                 progress=progress, threads=threads, backend=backend, parts_only=not conf.voxel)
    write_fused(out, points)
    normals = (points[0] if isinstance(points, list) else points).normals is not None
    info = to_dict(summary)
    info.pop("per_view", None)
    info["fractions"] = summary.fractions()
    info["normals"] = normals
    write_marker(stage_dir, STAGE, sconf, inputs={"workspace": workspace, "output": out}, summary=info)
    return out
