"""`mvsrecon synthetic OUT`: render a textured synthetic scene with exact ground truth."""
from __future__ import annotations

import re
from pathlib import Path

import typer

from .app import app, console, err_console
from .options import OVERWRITE_HELP, metavar

KINDS = ("objects", "room", "facade", "street", "relief")
"""mvsrecon.synthetic.scene.KINDS, without its import (tests/test_help.py holds them equal)."""
MAX_VIEWS = 1000
MAX_SIDE = 8192


def _parse_size(text: str) -> tuple[int, int]:
    from mvsrecon.errors import InputError

    m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if not m:
        raise InputError(f"--size must look like WIDTHxHEIGHT, e.g. 320x240 (got '{text}')")
    w, h = int(m.group(1)), int(m.group(2))
    if not (16 <= w <= MAX_SIDE and 16 <= h <= MAX_SIDE):
        raise InputError(f"--size {w}x{h}: each side must be in 16 .. {MAX_SIDE} pixels", fix="e.g. --size 320x240")
    return w, h


@app.command("synthetic")
def synthetic(
    out: Path = typer.Argument(..., help="Workspace folder to create (images/, sparse/, gt/)."),
    seed: int = typer.Option(0, help="Random seed: object placement, textures, camera jitter."),
    views: int = typer.Option(10, help="Number of cameras."),
    size: str = typer.Option("320x240", help="Image size WIDTHxHEIGHT in pixels."),
    kind: str = typer.Option("objects", metavar=metavar(KINDS),
                             help="Scene layout: objects (on a ground plane), room, facade, street (a long street that grows with --views, 1 m between cameras), relief (a facade with deep window recesses, balconies, overhangs)."),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
) -> None:
    """Render a deterministic textured scene plus its ground truth (depth, normals, mesh, cameras).

    OUT is a workspace later commands accept as it is: OUT/images, OUT/sparse (true cameras and
    visible sparse points); the ground truth lies in OUT/gt.
    """
    from rich.table import Table

    from mvsrecon.synthetic import SyntheticConfig, run_synthetic

    from .progress import ProgressView

    from mvsrecon.pipeline.checks import check_output_folder
    from mvsrecon.utils.limits import SEED_MAX, check_int

    # before any work (the scene's own checks come after the renderer is set up)
    check_int("--seed", seed, 0, SEED_MAX)
    check_int("--views", views, 2, MAX_VIEWS, fix="the default is 10")
    w, h = _parse_size(size)
    check_output_folder(out)
    conf = SyntheticConfig(seed=seed, views=views, width=w, height=h, kind=kind)
    with ProgressView(err_console) as view:
        s = run_synthetic(conf, out, overwrite=overwrite, progress=view)
    if "synthetic" in view.skipped:
        console.print(f"[green]up to date:[/] {out} (same options; pass --overwrite to redo)")
        return
    table = Table(title=f"synthetic scene ({s.seconds:.1f} s)", show_header=False)
    table.add_row("kind / seed", f"{kind} / {seed}")
    table.add_row("views", f"{s.views} x {s.size}")
    table.add_row("sparse points", f"{s.points} ({s.observations} observations)")
    table.add_row("mesh", f"{s.faces} triangles")
    table.add_row("extent", f"{s.extent:.3f}")
    table.add_row("images / sparse", f"{out / 'images'} / {out / 'sparse'}")
    table.add_row("ground truth", str(out / "gt"))
    console.print(table)
