"""`mvsrecon infer WORKSPACE`: depth maps for every view of an existing workspace."""
from __future__ import annotations

from pathlib import Path
from statistics import mean
from typing import Optional

import typer
from rich.table import Table

from mvsrecon.depth.config import DepthConfig
from mvsrecon.pipeline.options import InferOptions
from mvsrecon.scene.prepare import PrepareConfig
from viewer.config import ViewerOptions

from .app import PLANESWEEP_NOTE, app, console
from .cmd_view import live_view
from .options import OVERWRITE_HELP, build, unasked, with_config_options


@app.command("infer")
@with_config_options(DepthConfig, PrepareConfig, InferOptions, ViewerOptions)
def infer(
    workspace: Path = typer.Argument(..., metavar="WORKSPACE",
                                     help="COLMAP sparse model + images, COLMAP dense workspace, MVSNet folder, "
                                          "or an `mvsrecon sfm` output."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output folder (default: the workspace itself)."),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
    **values,
) -> None:
    """Estimate a depth map (and confidence, normals) for every view of WORKSPACE."""
    from mvsrecon.pipeline.checks import check_infer

    conf, prepare, options = build(DepthConfig, values), build(PrepareConfig, values), build(InferOptions, values)
    build(ViewerOptions, values).validate()  # --port, --max-points: refused before any input check
    check_infer(conf, workspace, out, prepare, options)  # before the stage (and torch) loads: fails at once
    live = live_view(values, out or workspace, also=(workspace,))  # --view: the viewer, fed by the stage's events

    from mvsrecon.pipeline.infer import infer_workspace

    from .progress import ProgressView

    with ProgressView(console, unasked=unasked("num_src")) as view, live:
        summary = infer_workspace(conf, workspace, out, prepare=prepare, options=options, overwrite=overwrite,
                                  progress=live.feed(view)).depth
    console.print(depth_table(summary))
    if summary.estimator == "planesweep":
        console.print(PLANESWEEP_NOTE)
    live.serve_until_stopped()


def depth_table(s) -> Table:
    """The depth stage's summary (a DepthSummary) as a table."""
    def views(reasons: dict[str, str]) -> str:
        listed = ", ".join(f"{k} ({v})" for k, v in list(reasons.items())[:5])
        return f"{len(reasons)}: {listed}" if reasons else "0"

    table = Table(title="depth stage", show_header=False)
    table.add_column("", style="bold")
    table.add_column("")
    table.add_row("estimator", s.estimator)
    table.add_row("views computed", str(len(s.computed)))
    table.add_row("views reused", str(len(s.reused)))
    table.add_row("views skipped", views(s.skipped))
    table.add_row("views failed", views(s.failed))
    if s.computed:
        table.add_row("time", f"{s.seconds:.1f} s total, {mean(s.computed.values()):.2f} s per view")
    if s.workers:
        table.add_row("workers", f"{len(s.workers)}: " + ", ".join(
            f"{w} ({r['views']} views, {r['seconds']:.1f} s)" for w, r in s.workers.items()))
    table.add_row("outputs", f"{s.out}/depth, confidence, normal, stereo/, preview/")
    table.add_row("stage complete", "yes" if s.complete else "no (other shards or failed views pending)")
    return table
