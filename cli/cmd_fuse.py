"""`mvsrecon fuse WORKSPACE`: fuse a depth workspace's maps into one coloured point cloud."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from .app import app, console


def summary_table(s, out: Path) -> Table:
    """The fusion summary (a FusionSummary) as a table."""
    n = max(1, s.pixels)
    table = Table(title="fusion", show_header=True)
    table.add_column("")
    table.add_column("count", justify="right")
    table.add_column("of depth pixels", justify="right")
    table.add_row("reference views", f"{s.views:,}", "")
    if s.views_without_depth:
        table.add_row("views without depth map", f"{s.views_without_depth:,}", "")
    table.add_row("pixels with depth", f"{s.pixels:,}", "100.0 %")
    for v, label in ((s.low_confidence, "below --conf"), (s.already_fused, "already fused"),
                     (s.inconsistent, "failed consistency"), (s.kept, "kept")):
        table.add_row(label, f"{v:,}", f"{100 * v / n:.1f} %")
    table.add_row("points written", f"{s.points:,}", "")
    table.add_row("source views", f"up to {s.num_src} per view", "")
    how = " (compiled kernels)" if s.backend == "kernels" else ""
    table.add_row("time", f"{s.seconds:.1f} s on {s.device}{how}", "")
    table.add_row("output", str(out), "")
    return table


@app.command("fuse")
def fuse_cmd(
    workspace: Path = typer.Argument(..., help="Depth workspace (the folder the depth stage wrote)."),
    conf: float = typer.Option(0.5, "--conf", help="Minimum confidence of a reference pixel (0..1)."),
    method: str = typer.Option("dynamic", "--method",
                               help="Consistency check: dynamic (MVSFormer's Tanks-and-Temples setting) or static "
                                    "(fixed thresholds, MVSFormer's DTU setting)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output PLY (default WORKSPACE/fusion/fused.ply); "
                                                           "its .vis is written beside it."),
    voxel: Optional[float] = typer.Option(None, "--voxel", help="Merge the points inside each voxel of this size."),
    num_sources: int = typer.Option(10, "--num-sources", help="Source views checked per reference."),
    pix_base: float = typer.Option(4.0, "--pix-base", help="dynamic: level-n reprojection threshold is n/pix-base px."),
    depth_base: float = typer.Option(1300.0, "--depth-base",
                                     help="dynamic: level-n relative depth threshold is n/depth-base."),
    max_reproj: float = typer.Option(1.0, "--max-reproj", help="static: largest reprojection error (px)."),
    max_depth_diff: float = typer.Option(0.01, "--max-depth-diff", help="static: largest relative depth difference."),
    min_views: int = typer.Option(2, "--min-views", help="static: agreeing sources needed (reference not counted)."),
    max_spread: float = typer.Option(0.05, "--max-spread",
                                     help="Relative inverse-depth spread within which 4 source pixels are read as "
                                          "one surface (bilinear); beyond it, as a depth edge."),
    no_mark: bool = typer.Option(False, "--no-mark",
                                 help="Do not mark fused source pixels (emits a surface point once per view)."),
    mark_radius: float = typer.Option(1.0, "--mark-radius",
                                      help="A point consumes the source pixels within this many px of where their "
                                           "depths were read (1: those interpolated from; 0.5: the nearest only, "
                                           "a denser cloud)."),
    device: str = typer.Option("auto", "--device",
                               help="auto (cuda when there is one, else cpu), cpu (compiled kernels) or cuda (torch)."),
    threads: Optional[int] = typer.Option(None, "--threads", help="CPU threads (default: all cores)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo a fusion made with other options."),
) -> None:
    """Check every depth map against its source views and fuse the consistent pixels into a PLY."""
    from mvsrecon.fusion import FusionConfig, default_output, run_fusion

    from .progress import ProgressView

    config = FusionConfig(method=method, conf=conf, num_sources=num_sources, pix_base=pix_base,
                          depth_base=depth_base, max_reproj=max_reproj, max_depth_diff=max_depth_diff,
                          min_views=min_views, voxel=voxel, mark_fused=not no_mark,
                          mark_radius=mark_radius, max_spread=max_spread)
    out = out if out is not None else default_output(workspace)
    with ProgressView(console) as view:
        summary = run_fusion(config, workspace, out, overwrite=overwrite, device=device, progress=view,
                             threads=threads)
    if summary.reused:
        console.print(f"[yellow]already fused with these options[/] → {out} (pass --overwrite to redo)")
    console.print(summary_table(summary, out))
    for warning in summary.warnings:
        console.print(f"[yellow]warning:[/] {warning}", highlight=False, soft_wrap=True)
