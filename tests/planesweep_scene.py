"""A tiny ray-cast scene of textured planar patches, with exact depth, for the plane-sweep tests.

Each view is rendered by intersecting every pixel's ray with a few textured rectangles
(nearest hit wins, so occlusion is exact), 2x2 supersampled; ground-truth depth is the z-depth
of the pixel-centre ray. Textures are sums of bilinear value noise at several scales, defined
on the rectangle's own coordinates, so every view sees the same surface.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mvsrecon.depth.base import ViewData


@dataclass
class Patch:
    origin: np.ndarray  # (3,) centre
    u: np.ndarray  # (3,) unit in-plane axis
    v: np.ndarray  # (3,) unit in-plane axis, orthogonal to u
    half: tuple[float, float]  # half extents along u, v
    seed: int
    cell: float = 0.03  # finest texture cell (world units)


def look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4,4) world-to-camera pose of a camera at ``center`` looking at ``target`` (y down)."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ center
    return T


def intrinsics(width: int, height: int, fx_ratio: float = 0.9) -> np.ndarray:
    f = fx_ratio * width
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])


def _texture(patch: Patch, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N,) in-plane coordinates -> (N,3) colours in [0,1]."""
    rng = np.random.default_rng(patch.seed)
    out = np.zeros((s.size, 3))
    total = 0.0
    for octave, weight in ((1, 0.45), (3, 0.35), (9, 0.2)):
        cell = patch.cell * octave
        n = 64
        grid = rng.random((3, n, n))
        gs, gt = s / cell, t / cell
        i0, j0 = np.floor(gs), np.floor(gt)
        fs, ft = gs - i0, gt - j0
        i0, j0 = i0.astype(np.int64) % n, j0.astype(np.int64) % n
        i1, j1 = (i0 + 1) % n, (j0 + 1) % n
        for c in range(3):
            g = grid[c]
            val = (g[i0, j0] * (1 - fs) * (1 - ft) + g[i1, j0] * fs * (1 - ft)
                   + g[i0, j1] * (1 - fs) * ft + g[i1, j1] * fs * ft)
            out[:, c] += weight * val
        total += weight
    return 0.1 + 0.8 * out / total


def render(patches: list[Patch], K: np.ndarray, T: np.ndarray, width: int, height: int,
           supersample: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """-> (image (H,W,3) uint8, depth (H,W) float32, 0 where no patch is hit)."""
    R, t = T[:3, :3], T[:3, 3]
    C = -R.T @ t

    def cast(xs: np.ndarray, ys: np.ndarray):
        rays_cam = np.linalg.inv(K) @ np.stack([xs, ys, np.ones_like(xs)])  # 3,N (z = 1)
        rays = R.T @ rays_cam  # 3,N world
        best = np.full(xs.size, np.inf)
        colour = np.zeros((xs.size, 3))
        for p in patches:
            n = np.cross(p.u, p.v)
            denom = n @ rays
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = (n @ (p.origin - C)) / denom
            P = C[:, None] + rays * tt
            s = p.u @ (P - p.origin[:, None])
            q = p.v @ (P - p.origin[:, None])
            hit = (tt > 1e-6) & (np.abs(s) <= p.half[0]) & (np.abs(q) <= p.half[1]) & (tt < best)
            hit &= np.isfinite(tt)
            if hit.any():
                best[hit] = tt[hit]
                colour[hit] = _texture(p, s[hit], q[hit])
        return best, colour

    ss = supersample
    ys, xs = np.mgrid[0:height * ss, 0:width * ss].astype(np.float64)
    xs = (xs + 0.5) / ss - 0.5
    ys = (ys + 0.5) / ss - 0.5
    _, colour = cast(xs.ravel(), ys.ravel())
    img = colour.reshape(height, ss, width, ss, 3).mean(axis=(1, 3))
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    depth, _ = cast(xs.ravel(), ys.ravel())
    depth = np.where(np.isfinite(depth), depth, 0.0).reshape(height, width)
    return (np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8), depth.astype(np.float32))


def default_patches(seed: int = 0) -> list[Patch]:
    """A slanted textured wall at ~6, a floor-like slab and a box face at ~4 in front of it."""
    ex, ey, ez = np.eye(3)
    tilt = np.deg2rad(15)
    wall_u = np.cos(tilt) * ex + np.sin(tilt) * ez
    return [
        Patch(np.array([0.0, 0.0, 6.0]), wall_u, ey, (6.0, 6.0), seed * 10 + 1),
        Patch(np.array([0.0, 1.4, 4.5]), ex, np.array([0, np.sin(0.3), np.cos(0.3)]), (3.0, 2.0), seed * 10 + 2),
        Patch(np.array([-0.3, -0.3, 4.0]), ex, ey, (0.6, 0.5), seed * 10 + 3, cell=0.02),
    ]


def camera_centres(n: int, radius: float = 0.6) -> list[np.ndarray]:
    """Reference at the origin, ``n - 1`` sources on a ring around it."""
    out = [np.zeros(3)]
    for i in range(n - 1):
        a = 2 * np.pi * i / (n - 1)
        out.append(np.array([radius * np.cos(a), 0.6 * radius * np.sin(a), 0.1 * np.sin(3 * a)]))
    return out


def make_views(width: int = 160, height: int = 120, n_views: int = 6, seed: int = 0,
               patches: list[Patch] | None = None, radius: float = 0.6
               ) -> tuple[list[ViewData], list[np.ndarray]]:
    """-> (views, gt depths); views[0] is the reference."""
    patches = default_patches(seed) if patches is None else patches
    K = intrinsics(width, height)
    target = np.array([0.0, 0.0, 5.5])
    views, depths = [], []
    for i, c in enumerate(camera_centres(n_views, radius)):
        T = look_at(c, target)
        img, d = render(patches, K, T, width, height)
        views.append(ViewData(image=img, K=K.copy(), T=T, name=f"v{i:02d}"))
        depths.append(d)
    return views, depths


def loose_range(depth: np.ndarray, widen: float = 1.6) -> tuple[float, float]:
    """A depth range around the true one, ``widen`` times wider in near/far ratio."""
    d = depth[depth > 0]
    near, far = float(d.min()), float(d.max())
    f = np.sqrt(widen)
    return near / f, far * f
