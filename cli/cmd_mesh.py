"""`mvsrecon mesh CLOUD`: screened Poisson mesh of a fused cloud, with density trimming."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from .app import app, console


@app.command("mesh")
def mesh_cmd(
    cloud: Path = typer.Argument(..., help="Fused point cloud (PLY, with normals as `mvsrecon fuse` writes them)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output mesh PLY (default: mesh.ply beside the cloud)."),
    depth: int = typer.Option(9, "--depth", help="Poisson octree depth (higher = finer, slower)."),
    trim: float = typer.Option(0.05, "--trim", help="Remove the vertices in this lowest quantile of Poisson density."),
) -> None:
    """Screened Poisson surface reconstruction (open3d), trimmed where the cloud gives no support."""
    from mvsrecon.mesh import poisson_mesh

    with console.status(f"meshing {cloud} (Poisson depth {depth})"):
        r = poisson_mesh(cloud, out, depth=depth, trim=trim)
    table = Table(title="mesh")
    table.add_column("")
    table.add_column("value", justify="right")
    table.add_row("input points", f"{r.points:,}")
    if r.estimated_normals:
        table.add_row("normals", "[yellow]estimated (the cloud has none)[/]")
    table.add_row("vertices", f"{r.vertices:,}")
    table.add_row("faces", f"{r.faces:,}")
    table.add_row("trimmed vertices", f"{r.trimmed_vertices:,}")
    table.add_row("time", f"{r.seconds:.1f} s")
    table.add_row("output", str(r.path))
    console.print(table)
