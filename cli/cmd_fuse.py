"""`mvsrecon fuse WORKSPACE`: fuse a depth workspace's maps into one coloured point cloud."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from mvsrecon.fusion.config import FusionConfig
from mvsrecon.pipeline.options import InferOptions

from .app import app, console
from .options import OVERWRITE_HELP, about_unasked, build, unasked, with_config_options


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
@with_config_options(FusionConfig, InferOptions, exclude=("shard", "weights", "precision", "executor", "ray_address"))
def fuse_cmd(
    workspace: Path = typer.Argument(..., metavar="WORKSPACE", help="Depth workspace (the folder the depth stage wrote)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output PLY (default WORKSPACE/fusion/fused.ply); "
                                                           "its .vis and .stage.json are written beside it."),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
    **values,
) -> None:
    """Check every depth map against its source views and fuse the consistent pixels into a PLY."""
    from mvsrecon.pipeline.checks import check_fuse
    from mvsrecon.utils.lock import folder_lock

    conf, options = build(FusionConfig, values), build(InferOptions, values)
    check_fuse(conf, workspace, out, options)  # before the stage (and torch) loads: fails at once

    from mvsrecon.fusion import default_output, run_fusion

    from .progress import ProgressView

    out = out if out is not None else default_output(workspace)
    with folder_lock(out.parent), ProgressView(console) as view:
        summary = run_fusion(conf, workspace, out, overwrite=overwrite, device=options.device,
                             progress=view, threads=options.threads)
    if summary.reused:
        console.print(f"[yellow]already fused with these options[/] → {out} (pass --overwrite to redo)")
    console.print(summary_table(summary, out))
    for warning in summary.warnings:
        if about_unasked(warning, unasked("num_src")):
            continue
        console.print(f"[yellow]warning:[/] {warning}", highlight=False, soft_wrap=True)
