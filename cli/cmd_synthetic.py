"""`mvsrecon synthetic OUT`: render a textured synthetic scene with exact ground truth."""
from __future__ import annotations

import re
from pathlib import Path

import typer

from .app import app, console


def _parse_size(text: str) -> tuple[int, int]:
    from mvsrecon.errors import InputError

    m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if not m:
        raise InputError(f"--size must look like WIDTHxHEIGHT, e.g. 320x240 (got '{text}')")
    return int(m.group(1)), int(m.group(2))


@app.command("synthetic")
def synthetic(
    out: Path = typer.Argument(..., help="Workspace folder to create (images/, sparse/, gt/)."),
    seed: int = typer.Option(0, help="Random seed: object placement, textures, camera jitter."),
    views: int = typer.Option(10, help="Number of cameras."),
    size: str = typer.Option("320x240", help="Image size WIDTHxHEIGHT in pixels."),
    kind: str = typer.Option("objects", help="Scene layout: objects (on a ground plane), room, facade."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo a folder made with other options."),
) -> None:
    """Render a deterministic textured scene plus its ground truth (depth, normals, mesh, cameras).

    OUT is a workspace later commands accept as it is: OUT/images, OUT/sparse (true cameras and
    visible sparse points); the ground truth lies in OUT/gt.
    """
    import json
    import time

    from rich.table import Table

    from mvsrecon.stage import read_marker
    from mvsrecon.synthetic import render_synthetic

    w, h = _parse_size(size)
    before = read_marker(out)
    start = time.perf_counter()
    path = render_synthetic(out, seed=seed, views=views, size=(w, h), kind=kind, overwrite=overwrite)
    after = read_marker(path) or {}
    if before is not None and before.get("finished_at") == after.get("finished_at"):
        console.print(f"[green]up to date:[/] {path} (same options; pass --overwrite to redo)")
        return
    info = json.loads((path / "gt" / "scene.json").read_text())
    table = Table(title=f"synthetic scene ({time.perf_counter() - start:.1f} s)", show_header=False)
    table.add_row("kind / seed", f"{info['kind']} / {info['seed']}")
    table.add_row("views", f"{info['views']} x {info['size'][0]}x{info['size'][1]}")
    table.add_row("sparse points", f"{info['sparse']['points']} ({info['sparse']['observations']} observations)")
    table.add_row("mesh", f"{info['mesh']['faces']} triangles")
    table.add_row("extent", f"{info['extent']:.3f}")
    table.add_row("images / sparse", f"{path / 'images'} / {path / 'sparse'}")
    table.add_row("ground truth", str(path / "gt"))
    console.print(table)
