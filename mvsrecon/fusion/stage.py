"""The fusion stage: ``run_fusion(conf, workspace, out) -> FusionSummary``.

The marker belongs to the cloud: ``OUT.stage.json`` beside ``OUT`` (default
``WORKSPACE/fusion/fused.ply``), so clouds fused with different options can share a folder. It
records the fusion config and the config hash of the depth stage that made the maps; a rerun with
the same of both is skipped, a different one is refused unless ``overwrite``. The cloud and its
``.vis`` are written atomically, the marker last.
"""
from __future__ import annotations

from pathlib import Path

from ..config import changed_keys, to_dict
from ..depth.workspace import depth_path, depth_stage_hash, load, record_path
from ..errors import StageConfigError
from ..io.vis import vis_path
from ..stage import Progress, check_stage, emit, option_name, read_marker, write_marker
from .core import fuse_scene
from .types import FusionSummary
from .config import FusionConfig
from .output import write_fused

STAGE = "fusion"


def default_output(workspace: str | Path) -> Path:
    return Path(workspace) / "fusion" / "fused.ply"


def _refuse_changed_depth(out: Path, sconf: dict, overwrite: bool) -> None:
    """StageConfigError, in words, when ``out`` was fused from depth maps that have changed since."""
    marker = read_marker(out)
    if overwrite or not marker or marker.get("stage") != STAGE:
        return
    previous = marker.get("config", {})
    if previous.get("depth_stage") == sconf["depth_stage"]:
        return
    keys = changed_keys(previous.get("fusion", {}), sconf["fusion"])
    also = f" (and the options changed: {', '.join(option_name(k) for k in keys)})" if keys else ""
    raise StageConfigError(f"the depth maps changed since this cloud was fused{also}", out,
                           "pass --overwrite to fuse the new maps, or choose another --out")


def _short_lists(summary: FusionSummary, num_src: int) -> list[str]:
    """Why some references were checked against fewer than ``num_src`` sources, if they were."""
    warnings = []
    possible = min(num_src, summary.views - 1)
    if possible < num_src:
        warnings.append(f"--num-src {num_src}: the workspace has {summary.views} views with depth maps, "
                        f"so each view was checked against at most {possible} others")
    if summary.short_views:
        warnings.append(f"{summary.short_views} of {summary.views} views rank fewer than {possible} source views "
                        f"with a depth map (fewest: {summary.fewest_sources}) and were checked against those: "
                        "scene.json ranks only the views that share sparse points with a view")
    return warnings


def _empty_cloud(summary: FusionSummary, conf: FusionConfig) -> list[str]:
    """Why the cloud has no point, when it has none."""
    if summary.points or not summary.views:
        return []
    if conf.min_views > summary.num_src:
        return [f"--min-views {conf.min_views}: no view has more than {summary.num_src} source views with a depth "
                f"map, so no pixel can have {conf.min_views} agreeing sources and the cloud is empty; "
                f"use --min-views {max(1, summary.num_src)} or less"]
    return [f"the cloud is empty: no pixel of the {summary.views} views passed the checks ({summary.pixels:,} with "
            f"depth, {summary.low_confidence:,} below --conf {conf.conf:g}, {summary.inconsistent:,} failed "
            "consistency); lower --conf or --min-views, or check the depth maps"]


def _lost_maps(scene, workspace: Path) -> list[str]:
    """A warning naming the views whose depth map the depth stage wrote (their record is there)
    but that is gone now, so fusion left them out; [] when none is."""
    lost = [v.name for v in scene.views
            if record_path(workspace, v.name).is_file() and not depth_path(workspace, v.name).is_file()]
    if not lost:
        return []
    listed = ", ".join(lost[:5]) + (" …" if len(lost) > 5 else "")
    return [f"{len(lost)} view(s) lost their depth map since the depth stage made it and were left out: {listed}; "
            f"`mvsrecon infer {workspace}` (or the same `mvsrecon run`) recomputes them, then fuse with --overwrite"]


def run_fusion(conf: FusionConfig, workspace: str | Path, out: str | Path | None = None, *,
               overwrite: bool = False, device: str | None = "auto", chunk: int = 1 << 20,
               cache_size: int | None = None, progress: Progress | None = None,
               threads: int | None = None, backend: str = "auto") -> FusionSummary:
    """Fuse the depth maps of ``workspace`` into the binary PLY ``out`` (and ``out.vis``).

    Returns the summary that the marker holds (``reused`` when the cloud was already made with
    these options). ``progress`` gets stage "fusion" events: start, an item per reference view
    (``points`` kept, ``seconds``), end. ``device``, ``threads`` and ``backend`` choose where and
    how the work runs (see :func:`fuse_scene`), not the result, so they are not hashed.
    """
    conf.validate()
    workspace = Path(workspace)
    out = Path(out) if out is not None else default_output(workspace)
    scene = load(workspace)
    sconf = {"fusion": to_dict(conf), "depth_stage": depth_stage_hash(workspace)}
    _refuse_changed_depth(out, sconf, overwrite)
    state = check_stage(out, STAGE, sconf, overwrite=overwrite)
    if state.done and out.is_file() and vis_path(out).is_file():
        summary = state.summary(FusionSummary)
        summary.reused = True
        emit(progress, STAGE, "end", status="skipped", summary=summary)
        return summary
    # without voxel merging the cloud is written part by part, never copied whole
    points, summary = fuse_scene(conf, scene, workspace, device=device, chunk=chunk, cache_size=cache_size,
                                 progress=progress, threads=threads, backend=backend, parts_only=not conf.voxel)
    write_fused(out, points)
    summary.warnings = _lost_maps(scene, workspace) + _short_lists(summary, conf.num_src) + _empty_cloud(summary, conf)
    write_marker(out, STAGE, sconf, inputs={"workspace": workspace}, summary=summary)
    emit(progress, STAGE, "end", summary=summary)
    return summary
