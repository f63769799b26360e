"""`mvsrecon run IMAGES OUT`: photos to a fused point cloud, every stage cached and resumable."""
from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from mvsrecon.depth.config import DepthConfig
from mvsrecon.fusion.config import FusionConfig
from mvsrecon.pipeline.checks import UNTIL
from mvsrecon.pipeline.options import InferOptions, RunConfig
from mvsrecon.scene.prepare import PrepareConfig
from mvsrecon.sfm.config import SfMConfig
from viewer.config import ViewerOptions

from .app import PLANESWEEP_NOTE, app, console, err_console
from .cmd_view import live_view
from .options import OVERWRITE_HELP, about_unasked, build, metavar, unasked, with_config_options


@app.command("run")
@with_config_options(SfMConfig, PrepareConfig, DepthConfig, FusionConfig, InferOptions, ViewerOptions)
def run_cmd(
    images: Path = typer.Argument(..., metavar="IMAGES", help="Folder of photos."),
    out: Path = typer.Argument(..., metavar="OUT",
                               help="Output folder (stages cached inside; rerun the same command to resume)."),
    until: str = typer.Option("fuse", "--until", metavar=metavar(UNTIL), help="Stop after this stage: sfm, infer or fuse."),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
    **values,
) -> None:
    """Structure from motion, depth maps and fusion: IMAGES → OUT/fused.ply."""
    from mvsrecon.pipeline.checks import check_run

    conf = RunConfig(sfm=build(SfMConfig, values), prepare=build(PrepareConfig, values),
                     depth=build(DepthConfig, values), fusion=build(FusionConfig, values))
    options = build(InferOptions, values)
    build(ViewerOptions, values).validate()  # --port, --max-points: refused before any input check
    check_run(conf, images, out, until, options)  # before the stages (and torch) load: fails at once
    live = live_view(values, out)  # --view: the viewer, fed by the run's events

    from mvsrecon.pipeline.run import run_pipeline

    from .progress import ProgressView

    said: list[str] = []

    def progress(ev) -> None:  # noqa: ANN001
        if ev.kind == "message":
            said.append(ev.name)
        view(ev)

    with ProgressView(err_console, unasked=unasked("num_src")) as view, live:
        result = run_pipeline(conf, images, out, until=until, overwrite=overwrite, options=options,
                              progress=live.feed(progress))
    table = Table(title="mvsrecon run", show_header=False)
    table.add_column("", style="bold")
    table.add_column("")
    table.add_row("images registered", result.sfm.registered_text())
    if result.prepare is not None:
        table.add_row("scene preparation", f"{len(result.prepare.views)} views, {result.prepare.pairs_scored} scored pairs")
    if result.depth is not None:
        reused = f", {len(result.depth.reused)} reused" if result.depth.reused else ""
        table.add_row("depth maps", f"{result.depth.depth_maps} ({result.depth.estimator}{reused})")
    if result.fusion is not None:
        table.add_row("points", f"{result.fusion.points:,}")
    for stage, seconds in result.seconds.items():
        table.add_row(f"time: {stage}", "reused" if stage in view.skipped else f"{seconds:.1f} s")
    table.add_row("COLMAP workspace", str(result.workspace))
    if result.cloud is not None:
        table.add_row("point cloud", str(result.cloud))
    console.print(table)
    for hint in result.sfm.hints:
        err_console.print(f"[cyan]hint:[/] {hint}", highlight=False)
    # a cap the depth stage already warned about ("--num-src 30: ...") is not said again
    flags_said = {text.split(":")[0] for text in said if text.startswith("--")}
    for warning in result.fusion.warnings if result.fusion else []:
        if warning.split(":")[0] not in flags_said and not about_unasked(warning, view.unasked):
            err_console.print(f"[yellow]warning:[/] {warning}", highlight=False)
    if result.depth is not None and result.depth.estimator == "planesweep":
        console.print(PLANESWEEP_NOTE)
    live.serve_until_stopped()
