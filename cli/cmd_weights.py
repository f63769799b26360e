"""`mvsrecon weights import|list|download`: install and inspect MVSFormer checkpoints."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.progress import BarColumn, DownloadColumn, Progress, TransferSpeedColumn
from rich.table import Table

from .app import app, console
from .options import metavar

weights_app = typer.Typer(help="Install and list MVSFormer network weights.", no_args_is_help=True)
app.add_typer(weights_app, name="weights")

VARIANT_HELP = "Network variant: mvsformer (Twins) or mvsformer-p (frozen DINO)."
VARIANTS = ("mvsformer", "mvsformer-p")
"""mvsrecon.model.variants.VARIANTS, without importing torch (tests/test_help.py holds them equal)."""


@weights_app.command("import")
def import_cmd(
    file: Path = typer.Argument(..., help="An official best.pth, its release .zip, or a checkpoint from `mvsrecon train`."),
    variant: str = typer.Option(..., "--variant", metavar=metavar(VARIANTS), help=VARIANT_HELP),
) -> None:
    """Verify a checkpoint against the variant's manifest and install it."""
    from mvsrecon.model.weights import import_weights, list_weights

    with console.status(f"verifying {file} as {variant}"):
        path = import_weights(file, variant)
    row = next(r for r in list_weights() if r["path"] == str(path))
    console.print(f"[green]installed[/] {row['variant']} → {path}\n  sha256 {row['sha256']}  "
                  f"({row['tensors']} tensors, {row['elements']:,} values)")


@weights_app.command("list")
def list_cmd() -> None:
    """Show which variants are installed, where, and their checksums."""
    from mvsrecon.model.weights import list_weights, weights_dir

    table = Table(title=f"MVSFormer weights in {weights_dir()}")
    for col in ("variant", "installed", "sha256", "source", "imported"):
        table.add_column(col)
    for r in list_weights():
        table.add_row(r["variant"], "[green]yes[/]" if r["installed"] else "[red]no[/]",
                      (r.get("sha256") or "")[:16], r.get("source") or "", r.get("imported_at") or "")
    console.print(table)
    if not any(r["installed"] for r in list_weights()):
        console.print("No weights installed: `mvsrecon infer` and `run` use the plane-sweep estimator. "
                      "Install with `mvsrecon weights import FILE --variant mvsformer`.")


@weights_app.command("download")
def download_cmd(
    variant: str = typer.Option(..., "--variant", metavar=metavar(VARIANTS), help=VARIANT_HELP),
    url: Optional[str] = typer.Option(None, "--url", help="Download from this URL (http(s):// or file://)."),
) -> None:
    """Download the release checkpoint (when the machine is online), verify and install it."""
    from mvsrecon.model.weights import download_weights

    with Progress("[progress.description]{task.description}", BarColumn(), DownloadColumn(),
                  TransferSpeedColumn(), console=console) as bar:
        task = bar.add_task(f"downloading {variant}", total=None)

        def on_chunk(done: int, total: int | None) -> None:
            bar.update(task, completed=done, total=total)

        path = download_weights(variant, url, progress=on_chunk)
    console.print(f"[green]installed[/] {variant} → {path}")
