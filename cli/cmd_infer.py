"""`mvsrecon infer WORKSPACE`: depth maps for every view of an existing workspace."""
from __future__ import annotations

from pathlib import Path
from statistics import mean
from typing import Optional

import typer
from rich.table import Table

from .app import app, console


def parse_shard(text: str | None) -> tuple[int, int] | None:
    from mvsrecon.errors import InputError

    if not text:
        return None
    try:
        i, n = (int(t) for t in text.split("/"))
    except ValueError:
        raise InputError(f"--shard must look like i/n (e.g. 0/4), got '{text}'") from None
    return i, n


@app.command("infer")
def infer(
    workspace: Path = typer.Argument(..., help="COLMAP sparse model + images, COLMAP dense workspace, MVSNet folder, or an `mvsrecon sfm` output."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output folder (default: the workspace itself)."),
    estimator: str = typer.Option("auto", help="auto (MVSFormer if weights are installed, else planesweep), mvsformer, mvsformer-p or planesweep."),
    num_src: int = typer.Option(10, "--num-src", help="Source views per reference view (10-20 recommended)."),
    max_size: Optional[int] = typer.Option(None, "--max-size", help="Cap the longer image side (K scaled); default native resolution."),
    device: str = typer.Option("auto", help="auto, cpu or cuda."),
    threads: Optional[int] = typer.Option(None, help="CPU threads (default: all cores)."),
    shard: Optional[str] = typer.Option(None, help="i/n: process every n-th view starting at i (for several machines on one shared folder)."),
    weights: Optional[Path] = typer.Option(None, help="Use this MVSFormer checkpoint instead of the installed one."),
    autocast: Optional[str] = typer.Option(None, help="bf16 or fp16 autocast for MVSFormer (CUDA)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo the stage even if it was made with another config."),
) -> None:
    """Estimate a depth map (and confidence, normals) for every view of WORKSPACE."""
    from mvsrecon.depth.stage import DepthConfig
    from mvsrecon.pipeline.infer import InferOptions, infer_workspace

    from .progress import ProgressView

    conf = DepthConfig(estimator=estimator, num_src=num_src, max_size=max_size)
    opts = InferOptions(device=device, threads=threads, shard=parse_shard(shard),
                        weights=str(weights) if weights else None, autocast=autocast)
    with ProgressView(console) as view:
        summary = infer_workspace(conf, workspace, out, options=opts, overwrite=overwrite, progress=view)
    console.print(depth_table(summary))
    if summary.estimator == "planesweep":
        console.print("[dim]depth from the weights-free plane-sweep estimator; for MVSFormer install weights with "
                      "`mvsrecon weights import FILE --variant mvsformer`[/]")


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
    table.add_row("outputs", f"{s.out}/depth, confidence, normal, stereo/, preview/")
    table.add_row("stage complete", "yes" if s.complete else "no (other shards or failed views pending)")
    return table
