"""`mvsrecon sfm IMAGES OUT` (poses from photos) and `mvsrecon prepare WORKSPACE [OUT]`."""
from __future__ import annotations

import contextlib
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from .app import app, console, err_console


@contextlib.contextmanager
def _interruptible():
    """Ctrl-C: say how to resume and exit 130. (typer turns KeyboardInterrupt into an exit code
    that ``cli.app.main`` drops in non-standalone mode, so the status must be set here.)"""
    try:
        yield
    except KeyboardInterrupt:
        err_console.print("[red]interrupted[/] (rerun the same command to resume)")
        sys.exit(130)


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
        ("images", f"{s.images} used of {s.files} files"), ("registered", f"{s.registered} / {s.images}"),
        ("3D points", str(s.points)), ("mean reprojection error", f"{s.mean_reprojection_error:.3f} px"),
        ("mean track length", f"{s.mean_track_length:.2f}"), ("verified image pairs", str(s.verified_pairs)),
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

    from .progress import ProgressView

    with _interruptible(), ProgressView(err_console) as view:
        summary = run_prepare(conf, workspace, out, overwrite=overwrite, progress=view)
    console.print(prepare_summary_table(summary))
    console.print(f"MVSNet scene: {out}")


@app.command("sfm")
def sfm_command(
    images: Path = typer.Argument(..., help="Folder of photos (JPEG, PNG, TIFF...)."),
    out: Path = typer.Argument(..., help="Output folder: database.db, sparse/, dense/, mvsnet/."),
    camera_model: str = typer.Option("SIMPLE_RADIAL", "--camera-model",
                                     help="COLMAP camera model (SIMPLE_RADIAL, RADIAL, OPENCV, PINHOLE...)."),
    single_camera: bool = typer.Option(False, "--single-camera",
                                       help="All photos come from one camera with fixed zoom: share intrinsics."),
    camera_params: str = typer.Option("", "--camera-params",
                                      help="Known intrinsics, COLMAP's list for the model (e.g. f,cx,cy,k)."),
    matcher: str = typer.Option("exhaustive", "--matcher",
                                help="exhaustive (every pair, up to a few hundred photos) or sequential (video)."),
    overlap: int = typer.Option(10, "--overlap", help="Sequential matcher: frames matched after each frame."),
    mapper: str = typer.Option("incremental", "--mapper", help="incremental or global."),
    max_image_size: int = typer.Option(3200, "--max-image-size",
                                       help="SIFT on images downscaled to this longer side; -1 = full size."),
    max_features: int = typer.Option(8192, "--max-features", help="Most SIFT features per image."),
    undistort_max_size: int = typer.Option(-1, "--undistort-max-size",
                                           help="Longer side of the undistorted images; -1 = photo size."),
    seed: int = typer.Option(0, "--seed", help="Random seed of RANSAC and mapping."),
    threads: int = typer.Option(-1, "--threads", help="CPU threads; -1 = all cores."),
    prepare: bool = typer.Option(True, "--prepare/--no-prepare",
                                 help="Also compute depth ranges and source views into OUT/mvsnet."),
    num_src: int = typer.Option(10, "--num-src", help="Source views kept per view (scene preparation)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo the stage when its config changed."),
) -> None:
    """Camera poses and sparse points from photos (pycolmap SfM), undistorted into a COLMAP dense
    workspace, then depth ranges and source views in MVSNet format."""
    from mvsrecon.scene.prepare import PrepareConfig
    from mvsrecon.sfm import SfMConfig, run_sfm

    from .progress import ProgressView

    conf = SfMConfig(camera_model=camera_model, single_camera=single_camera, camera_params=camera_params,
                     max_image_size=max_image_size, max_num_features=max_features, matcher=matcher,
                     sequential_overlap=overlap, mapper=mapper, undistort_max_image_size=undistort_max_size,
                     seed=seed, num_threads=threads)
    with _interruptible(), ProgressView(err_console) as view:
        summary = run_sfm(conf, images, out, overwrite=overwrite, progress=view)
    for hint in summary.hints:
        err_console.print(f"[cyan]hint:[/] {hint}", highlight=False)
    console.print(sfm_summary_table(summary))
    if prepare:
        _prepare(out, out / "mvsnet", PrepareConfig(num_src=num_src), overwrite)


@app.command("prepare")
def prepare_command(
    workspace: Path = typer.Argument(..., help="An SfM output folder, a COLMAP workspace (images/ + sparse/), "
                                               "a dense workspace, or an MVSNet folder."),
    out: Optional[Path] = typer.Argument(None, help="Output MVSNet folder (default: WORKSPACE/mvsnet)."),
    num_src: int = typer.Option(10, "--num-src", help="Source views kept per view."),
    theta0: float = typer.Option(5.0, "--theta0", help="Preferred triangulation angle in degrees."),
    sigma1: float = typer.Option(1.0, "--sigma1", help="Score width in degrees below theta0."),
    sigma2: float = typer.Option(10.0, "--sigma2", help="Score width in degrees above theta0."),
    depth_margin: float = typer.Option(0.25, "--depth-margin",
                                       help="Depth-range padding, as a fraction of the 1st-99th percentile spread."),
    min_points: int = typer.Option(20, "--min-points",
                                   help="Views seeing fewer sparse points borrow their neighbours' range."),
    depth_num: int = typer.Option(192, "--depth-num", help="Depth planes written into the cam files."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo the stage when its config changed."),
) -> None:
    """Depth ranges and source views (MVSNet view selection) of a reconstruction, written in MVSNet
    format (cams/, pair.txt, images/)."""
    from mvsrecon.scene.prepare import PrepareConfig

    conf = PrepareConfig(num_src=num_src, theta0=theta0, sigma1=sigma1, sigma2=sigma2,
                         depth_margin=depth_margin, min_points=min_points, depth_num=depth_num)
    _prepare(workspace, out if out is not None else workspace / "mvsnet", conf, overwrite)
