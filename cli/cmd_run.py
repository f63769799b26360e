"""`mvsrecon run IMAGES OUT`: photos to a fused point cloud, every stage cached and resumable."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from .app import app, console, err_console


@app.command("run")
def run_cmd(
    images: Path = typer.Argument(..., help="Folder of photos."),
    out: Path = typer.Argument(..., help="Output folder (stages cached inside; rerun the same command to resume)."),
    until: str = typer.Option("fuse", "--until", help="Stop after this stage: sfm, infer or fuse."),
    # SfM
    camera_model: str = typer.Option("SIMPLE_RADIAL", "--camera-model", help="COLMAP camera model fitted to the photos."),
    single_camera: bool = typer.Option(False, "--single-camera", help="All photos share one camera's intrinsics."),
    matcher: str = typer.Option("exhaustive", "--matcher", help="exhaustive, or sequential for video frames."),
    mapper: str = typer.Option("incremental", "--mapper", help="incremental or global."),
    max_image_size: int = typer.Option(3200, "--max-image-size", help="SIFT image size cap (longer side)."),
    # depth
    estimator: str = typer.Option("auto", "--estimator", help="auto, mvsformer, mvsformer-p or planesweep."),
    num_src: int = typer.Option(10, "--num-src", help="Source views per reference view."),
    max_size: Optional[int] = typer.Option(None, "--max-size", help="Cap the longer side of the depth maps."),
    device: str = typer.Option("auto", "--device", help="auto, cpu or cuda."),
    threads: Optional[int] = typer.Option(None, "--threads", help="CPU threads (default: all cores)."),
    # fusion
    conf: float = typer.Option(0.5, "--conf", help="Fusion: minimum pixel confidence (0..1)."),
    method: str = typer.Option("dynamic", "--method", help="Fusion consistency check: dynamic or static."),
    voxel: Optional[float] = typer.Option(None, "--voxel", help="Fusion: merge points per voxel of this size."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo stages whose config changed."),
) -> None:
    """Structure from motion, depth maps and fusion: IMAGES → OUT/fused.ply."""
    from mvsrecon.fusion import FusionConfig
    from mvsrecon.depth.stage import DepthConfig
    from mvsrecon.pipeline.infer import InferOptions
    from mvsrecon.pipeline.run import RunConfig, run_pipeline
    from mvsrecon.sfm import SfMConfig

    from .progress import ProgressView

    sfm_conf = SfMConfig(camera_model=camera_model, single_camera=single_camera, matcher=matcher, mapper=mapper,
                         max_image_size=max_image_size)
    run_conf = RunConfig(sfm=sfm_conf, depth=DepthConfig(estimator=estimator, num_src=num_src, max_size=max_size),
                         fusion=FusionConfig(method=method, conf=conf, num_sources=num_src, voxel=voxel))
    with ProgressView(console) as view:
        result = run_pipeline(run_conf, images, out, until=until, overwrite=overwrite,
                              options=InferOptions(device=device, threads=threads), console=err_console,
                              depth_progress=view, fusion_progress=view)
    for w in result.warnings:
        err_console.print(f"[yellow]warning:[/] {w}", highlight=False)
    table = Table(title="mvsrecon run", show_header=False)
    table.add_column("", style="bold")
    table.add_column("")
    table.add_row("images registered", f"{result.registered} / {result.images}")
    if "depth" in result.seconds:
        table.add_row("depth maps", f"{result.depth_maps} ({result.estimator})")
    if result.cloud is not None:
        table.add_row("points", f"{result.points:,}")
    for stage, seconds in result.seconds.items():
        table.add_row(f"time: {stage}", f"{seconds:.1f} s")
    table.add_row("COLMAP workspace", str(result.workspace))
    if result.cloud is not None:
        table.add_row("point cloud", str(result.cloud))
    console.print(table)
    if result.estimator == "planesweep":
        console.print("[dim]depth maps came from the weights-free plane-sweep estimator; for MVSFormer install "
                      "weights with `mvsrecon weights import FILE --variant mvsformer`[/]")
