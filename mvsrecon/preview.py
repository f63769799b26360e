"""Offscreen preview of a point cloud: z-buffered point splatting in numpy (no GPU, no display).

``render_points`` looks at the cloud's robust centre from a chosen direction with a pinhole
camera whose field of view frames the cloud, splats every point as a small square with a
z-buffer, and shades it with its colour. It is meant for README pictures and quick looks, not
for measurement.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputError
from .utils.limits import check_int


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """World-to-camera (4,4) for a camera at ``eye`` (3,) looking at ``target`` (3,), y down.

    ``up`` (3,) is the world direction that should appear up in the image.
    """
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(-up, z)
    if np.linalg.norm(x) < 1e-9:  # looking along up: pick any perpendicular
        x = np.cross(np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0]), z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z])
    T[:3, 3] = -T[:3, :3] @ eye
    return T


def render_points(xyz: np.ndarray, rgb: np.ndarray | None, *, width: int = 800, height: int = 600,
                  direction: np.ndarray | None = None, up: np.ndarray | None = None,
                  point_size: int = 2, fov_deg: float = 40.0, background: int = 255) -> np.ndarray:
    """Render points (N,3) with colours (N,3) uint8 into an (height,width,3) uint8 image.

    ``direction`` (3,) is the viewing direction (camera to cloud), default an oblique view
    (1, 1, 1) scaled to the cloud; ``up`` defaults to -y (the usual up of COLMAP/OpenCV worlds).
    """
    xyz = np.asarray(xyz, np.float64)
    if len(xyz) == 0:
        raise InputError("the point cloud is empty: nothing to render")
    rgb = np.full((len(xyz), 3), 80, np.uint8) if rgb is None else np.asarray(rgb, np.uint8)
    lo, hi = np.percentile(xyz, 2, axis=0), np.percentile(xyz, 98, axis=0)
    center = (lo + hi) / 2
    radius = max(np.linalg.norm(hi - lo) / 2, 1e-9)
    d = np.array([-1.0, 1.0, 1.0]) if direction is None else np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    up = np.array([0.0, -1.0, 0.0]) if up is None else np.asarray(up, np.float64)
    f = 0.5 * min(width, height) / np.tan(np.radians(fov_deg) / 2)
    distance = radius / np.sin(np.radians(fov_deg) / 2)
    T = look_at(center - d * distance, center, up)
    cam = xyz @ T[:3, :3].T + T[:3, 3]  # N,3
    z = cam[:, 2]
    keep = z > 1e-6
    cam, z, rgb = cam[keep], z[keep], rgb[keep]
    u = np.round(f * cam[:, 0] / z + (width - 1) / 2).astype(np.int64)
    v = np.round(f * cam[:, 1] / z + (height - 1) / 2).astype(np.int64)
    image = np.full((height, width, 3), background, np.uint8)
    zbuf = np.full(height * width, np.inf)
    order = np.argsort(-z)  # far first, so nearer points overwrite
    u, v, z, rgb = u[order], v[order], z[order], rgb[order]
    r = max(point_size, 1)
    for dy in range(-(r // 2), r - r // 2):
        for dx in range(-(r // 2), r - r // 2):
            uu, vv = u + dx, v + dy
            ok = (uu >= 0) & (uu < width) & (vv >= 0) & (vv < height)
            idx = vv[ok] * width + uu[ok]
            zz, cc = z[ok], rgb[ok]
            # nearest point per pixel: sort by (pixel, depth) and take the first of each pixel
            o = np.lexsort((zz, idx))
            idx, zz, cc = idx[o], zz[o], cc[o]
            first = np.ones(len(idx), bool)
            first[1:] = idx[1:] != idx[:-1]
            idx, zz, cc = idx[first], zz[first], cc[first]
            better = zz < zbuf[idx]
            zbuf[idx[better]] = zz[better]
            image.reshape(-1, 3)[idx[better]] = cc[better]
    return image


MAX_SIDE = 16384
"""Largest preview width or height (a 16384 x 16384 image takes 0.8 GB)."""
MAX_POINT_SIZE = 64


def check_preview_options(width: int, height: int, point_size: int) -> None:
    """InputError naming the flag for an image size or splat size that cannot be rendered."""
    check_int("--width", width, 16, MAX_SIDE, fix="the default is 800")
    check_int("--height", height, 16, MAX_SIDE, fix="the default is 600")
    check_int("--point-size", point_size, 1, MAX_POINT_SIZE, fix="the default is 2 pixels")


def preview_ply(ply: str | Path, out: str | Path, *, width: int = 800, height: int = 600,
                point_size: int = 2, direction: np.ndarray | None = None, up: np.ndarray | None = None) -> Path:
    """Render the point cloud in ``ply`` to the image ``out`` (PNG/JPEG); returns ``out``."""
    from .io.images import write_image
    from .io.ply import read_ply

    check_preview_options(width, height, point_size)
    data = read_ply(ply)
    img = render_points(data["xyz"], data.get("rgb"), width=width, height=height, point_size=point_size,
                        direction=direction, up=up)
    write_image(out, img)
    return Path(out)
