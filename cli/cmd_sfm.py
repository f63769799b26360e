"""`mvsrecon sfm IMAGES OUT` (poses from photos) and `mvsrecon prepare WORKSPACE [OUT]`."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from mvsrecon.scene.prepare import PrepareConfig
from mvsrecon.sfm.config import SfMConfig

from .app import app, console, err_console
from .options import OVERWRITE_HELP, build, with_config_options


def _table(title: str, rows: list[tuple[str, str]]) -> Table:
    table = Table(title=title, show_header=False)
    table.add_column("", style="bold")
    table.add_column("")
    for row in rows:
        table.add_row(*row)
    return table


def sfm_summary_table(s) -> Table:
    """A table of an :class:`mvsrecon.sfm.SfMSummary`."""
    return _table("structure from motion", [
        ("images", f"{s.images} used of {s.files} files"), ("registered", s.registered_text()),
        ("3D points", str(s.points)), ("mean reprojection error", f"{s.mean_reprojection_error:.3f} px"),
        ("mean track length", f"{s.mean_track_length:.2f}"),
        ("cameras", str(s.cameras) + (f" (principal point refined: {s.refined_principal_points})"
                                      if s.refined_principal_points else "")),
        ("matched image pairs", f"{s.planned_pairs} ({s.matcher})"), ("verified image pairs", str(s.verified_pairs)),
        ("computed by this run", f"features of {s.extracted} photos, matches of {s.matched_pairs} pairs"),
        *[(f"Ray worker {w}", ", ".join(f"{n} {k}" for k, n in sorted(c.items()))) for w, c in sorted(s.workers.items())],
        *[(f"time: {step}", f"{seconds:.1f} s") for step, seconds in s.times], ("dense workspace", s.dense)])


def prepare_summary_table(s) -> Table:
    """A table of an :class:`mvsrecon.scene.stage.PrepareSummary`."""
    rows = [("views", str(len(s.views)))]
    if s.views:
        near, far = min(v["near"] for v in s.views), max(v["far"] for v in s.views)
        counts = [len(v["sources"]) for v in s.views]
        rows += [("depth range", f"near {near:.4g} .. far {far:.4g}"),
                 ("source views", f"{min(counts)} .. {max(counts)} per view")]
    rows.append(("fallback ranges", str(sum(1 for v in s.views if v.get("range_from") != "own points"))))
    return _table("scene preparation", rows + [(f"time: {step}", f"{seconds:.1f} s") for step, seconds in s.times])


def _prepare(workspace: Path, out: Path, conf, overwrite: bool) -> None:
    from mvsrecon.scene.stage import run_prepare
    from mvsrecon.utils.lock import folder_lock

    from .progress import ProgressView

    with folder_lock(out), ProgressView(err_console) as view:
        summary = run_prepare(conf, workspace, out, overwrite=overwrite, progress=view)
    console.print(prepare_summary_table(summary))
    console.print(f"MVSNet scene: {out}")


@app.command("sfm")
@with_config_options(SfMConfig, PrepareConfig)
def sfm_command(
    images: Path = typer.Argument(..., metavar="IMAGES", help="Folder of photos (JPEG, PNG, TIFF...)."),
    out: Path = typer.Argument(..., metavar="OUT", help="Output folder: database.db, sparse/, dense/, mvsnet/."),
    prepare: bool = typer.Option(True, "--prepare/--no-prepare",
                                 help="Also compute depth ranges and source views into OUT/mvsnet."),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
    **values,
) -> None:
    """Camera poses and sparse points from photos (pycolmap SfM), undistorted into a COLMAP dense
    workspace, then depth ranges and source views in MVSNet format."""
    from mvsrecon.pipeline.checks import check_sfm
    from mvsrecon.sfm import run_sfm
    from mvsrecon.utils.lock import folder_lock

    from .progress import ProgressView

    conf, prepare_conf = build(SfMConfig, values), build(PrepareConfig, values)
    check_sfm(conf, images, out, prepare_conf if prepare else None)
    with folder_lock(out):
        with ProgressView(err_console) as view:
            summary = run_sfm(conf, images, out, overwrite=overwrite, progress=view)
        for hint in summary.hints:
            err_console.print(f"[cyan]hint:[/] {hint}", highlight=False)
        console.print(sfm_summary_table(summary))
        if prepare:
            _prepare(out, out / "mvsnet", prepare_conf, overwrite)


@app.command("prepare")
@with_config_options(PrepareConfig)
def prepare_command(
    workspace: Path = typer.Argument(..., metavar="WORKSPACE",
                                     help="An SfM output folder, a COLMAP workspace (images/ + sparse/), "
                                          "a dense workspace, or an MVSNet folder."),
    out: Optional[Path] = typer.Argument(None, help="Output MVSNet folder (default: WORKSPACE/mvsnet)."),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
    **values,
) -> None:
    """Depth ranges and source views (MVSNet view selection) of a reconstruction, written in MVSNet
    format (cams/, pair.txt, images/)."""
    from mvsrecon.pipeline.checks import check_prepare

    conf, out = build(PrepareConfig, values), out if out is not None else workspace / "mvsnet"
    check_prepare(conf, workspace, out)
    _prepare(workspace, out, conf, overwrite)
