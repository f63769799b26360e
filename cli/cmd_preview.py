"""`mvsrecon preview CLOUD OUT.png`: a picture of a point cloud, rendered offscreen."""
from __future__ import annotations

from pathlib import Path

import typer

from .app import app, console


@app.command("preview")
def preview(
    cloud: Path = typer.Argument(..., help="A PLY point cloud (e.g. OUT/fused.ply)."),
    out: Path = typer.Argument(..., help="Image to write (.png or .jpg)."),
    width: int = typer.Option(800, help="Image width in pixels."),
    height: int = typer.Option(600, help="Image height in pixels."),
    point_size: int = typer.Option(2, help="Splat size in pixels."),
    direction: str = typer.Option("-1,1,1", help="Viewing direction x,y,z (camera towards the cloud)."),
    up: str = typer.Option("0,-1,0", help="World direction that appears up."),
) -> None:
    """Render a point cloud to an image with numpy point splatting (no display or GPU needed)."""
    import numpy as np

    from mvsrecon.errors import InputError
    from mvsrecon.preview import check_preview_options, preview_ply

    check_preview_options(width, height, point_size)

    def vec(text: str, name: str):
        try:
            v = np.array([float(t) for t in text.split(",")])
        except ValueError:
            v = np.zeros(0)
        if v.shape != (3,) or not np.linalg.norm(v) > 0:
            raise InputError(f"--{name} must be three comma-separated numbers, not all zero (got '{text}')")
        return v

    if not cloud.is_file():
        raise InputError("point cloud not found", cloud, "pass the path of a .ply file")
    path = preview_ply(cloud, out, width=width, height=height, point_size=point_size,
                       direction=vec(direction, "direction"), up=vec(up, "up"))
    console.print(f"wrote {path}")
