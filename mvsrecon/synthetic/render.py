"""Ray casting of a :class:`~mvsrecon.synthetic.scene.SyntheticScene`.

Geometry (depth, normals) comes from one exact ray through each pixel centre; colour is
the mean of ``ss x ss`` supersamples per pixel (anti-aliasing), each shaded as
``albedo(point) * (ambient + (1 - ambient) * max(0, n . light))`` — view-independent
Lambertian shading, so a surface point has one colour in every view.

Rays are ``C + t R^T K^-1 [x y 1]^T`` so that ``t`` is the z-depth. Each primitive is tested
only against the rays inside its projected bounding box (screen-space culling).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..scene.model import View
from .primitives import rowmul
from .scene import SyntheticScene


@dataclass
class Hits:
    """First hits of a grid of rays: ``t`` (H,W) z-depth (inf: none), ``normal`` (H,W,3) world,
    ``prim`` (H,W) int64 primitive index (-1: none)."""

    t: np.ndarray
    normal: np.ndarray
    prim: np.ndarray


def ray_dirs(view: View, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """World ray directions with unit camera-z through pixels (xs, ys) (N,) -> (N,3):
    ``R^T K^-1 [x y 1]^T``."""
    Ki = np.linalg.inv(view.K)
    cam_x = Ki[0, 0] * xs + Ki[0, 1] * ys + Ki[0, 2]  # N
    cam_y = Ki[1, 1] * ys + Ki[1, 2]  # N
    R = view.R
    return cam_x[:, None] * R[0] + cam_y[:, None] * R[1] + R[2]  # N,3


def _screen_rect(view: View, lo: np.ndarray, hi: np.ndarray):
    """Pixel rectangle (x0, x1, y0, y1) that holds the projection of the box [lo, hi] (3,), a
    rectangle covering everything if part of the box is behind the camera, or None if all of it is."""
    corners = np.array([[lo[0] if i & 1 == 0 else hi[0], lo[1] if i & 2 == 0 else hi[1],
                         lo[2] if i & 4 == 0 else hi[2]] for i in range(8)])  # 8,3
    cam = corners @ view.R.T + view.t  # 8,3
    if np.all(cam[:, 2] <= 1e-6):
        return None
    if np.any(cam[:, 2] <= 1e-6):
        return -np.inf, np.inf, -np.inf, np.inf
    pix = cam @ view.K.T  # 8,3
    x = pix[:, 0] / pix[:, 2]
    y = pix[:, 1] / pix[:, 2]
    return x.min() - 1, x.max() + 1, y.min() - 1, y.max() + 1


def _cast(scene: SyntheticScene, view: View, dirs: np.ndarray, select) -> Hits:
    """First hits of rays ``dirs`` (N,3) from ``view``'s centre; ``select(rect)`` gives the
    indices of the rays inside a pixel rectangle (screen-space culling)."""
    origin = view.center
    t = np.full(len(dirs), np.inf)
    normal = np.zeros((len(dirs), 3))
    prim = np.full(len(dirs), -1, np.int64)
    for k, p in enumerate(scene.primitives):
        rect = _screen_rect(view, *p.aabb())
        if rect is None:
            continue
        idx = select(rect)
        if len(idx) == 0:
            continue
        d = dirs[idx]  # n,3
        tk, nk = p.intersect(origin, d)
        better = tk < t[idx]
        if better.any():
            sel = idx[better]
            nb = nk[better]
            flip = np.einsum("ij,ij->i", nb, d[better]) > 0
            nb[flip] *= -1  # face the camera
            t[sel], normal[sel], prim[sel] = tk[better], nb, k
    return Hits(t, normal, prim)


def cast_pixels(scene: SyntheticScene, view: View, xs: np.ndarray, ys: np.ndarray) -> Hits:
    """First hits of the rays of ``view`` through pixel coordinates (xs, ys) (N,) -> Hits with
    fields of shape (N,), normals facing the camera. A primitive is tested only against the
    rays inside its projected bounding box."""
    xs = np.asarray(xs, np.float64).ravel()
    ys = np.asarray(ys, np.float64).ravel()

    def select(rect):
        x0, x1, y0, y1 = rect
        return np.nonzero((xs >= x0) & (xs <= x1) & (ys >= y0) & (ys <= y1))[0]

    return _cast(scene, view, ray_dirs(view, xs, ys), select)


def cast_grid(scene: SyntheticScene, view: View, scale: int = 1) -> Hits:
    """First hits of ``scale x scale`` rays per pixel of ``view``, on a regular sub-grid: sample
    (i, j) at pixel coordinates ((j + 0.5) / scale - 0.5, (i + 0.5) / scale - 0.5); scale 1
    gives the pixel centres. Fields (H*scale, W*scale[, 3])."""
    h, w = view.height * scale, view.width * scale
    gx, gy = np.meshgrid((np.arange(w) + 0.5) / scale - 0.5, (np.arange(h) + 0.5) / scale - 0.5)

    def select(rect):
        x0, x1, y0, y1 = rect  # pixel coordinates -> grid indices
        c0 = max(int(np.floor((x0 + 0.5) * scale - 0.5)), 0) if np.isfinite(x0) else 0
        c1 = min(int(np.ceil((x1 + 0.5) * scale - 0.5)) + 1, w) if np.isfinite(x1) else w
        r0 = max(int(np.floor((y0 + 0.5) * scale - 0.5)), 0) if np.isfinite(y0) else 0
        r1 = min(int(np.ceil((y1 + 0.5) * scale - 0.5)) + 1, h) if np.isfinite(y1) else h
        if c0 >= c1 or r0 >= r1:
            return np.zeros(0, np.int64)
        return (np.arange(r0, r1)[:, None] * w + np.arange(c0, c1)[None, :]).ravel()

    hits = _cast(scene, view, ray_dirs(view, gx.ravel(), gy.ravel()), select)
    return Hits(hits.t.reshape(h, w), hits.normal.reshape(h, w, 3), hits.prim.reshape(h, w))


def cast_rays(scene: SyntheticScene, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First hits of arbitrary rays from one ``origin`` (3,): dirs (N,3) -> t (N,) (inf: none),
    prim (N,) int64 (-1: none). No culling: for modest N (visibility checks)."""
    t = np.full(len(dirs), np.inf)
    prim = np.full(len(dirs), -1, np.int64)
    for k, p in enumerate(scene.primitives):
        tk, _ = p.intersect(origin, dirs)
        better = tk < t
        t[better], prim[better] = tk[better], k
    return t, prim


def shade(scene: SyntheticScene, points: np.ndarray, normals: np.ndarray, prim: np.ndarray,
          footprint: np.ndarray) -> np.ndarray:
    """Linear RGB (N,3) in [0,1] of surface points (N,3) with normals (N,3) on primitives (N,),
    seen with pixel ``footprint`` (N,) (world units)."""
    albedo = scene.texture.albedo(points, prim, footprint)  # N,3
    lam = np.clip(rowmul(normals, scene.light), 0.0, 1.0)  # N
    return albedo * (scene.ambient + (1 - scene.ambient) * lam)[:, None].astype(np.float32)


def _edge_pixels(hits: Hits) -> np.ndarray:
    """(H,W) bool: pixels next to a change of primitive or of normal (silhouettes, creases),
    where supersampling is needed; inside a smooth surface the prefiltered texture suffices."""
    prim, n = hits.prim, hits.normal
    edge = np.zeros(prim.shape, bool)
    for axis in (0, 1):
        a = [slice(None), slice(None)]
        b = [slice(None), slice(None)]
        a[axis], b[axis] = slice(0, -1), slice(1, None)
        a, b = tuple(a), tuple(b)
        diff = (prim[a] != prim[b]) | (np.einsum("ijk,ijk->ij", n[a], n[b]) < 0.995)  # > ~6 deg: a crease
        edge[a] |= diff
        edge[b] |= diff
    return edge


def _colour(scene: SyntheticScene, view: View, xs: np.ndarray, ys: np.ndarray, hits: Hits) -> np.ndarray:
    """Linear RGB (N,3) of the rays through pixels (xs, ys) (N,) with their first hits."""
    rgb = np.empty((len(xs), 3), np.float32)
    rgb[:] = np.asarray(scene.sky, np.float32)
    m = np.isfinite(hits.t)
    if m.any():
        d = ray_dirs(view, xs[m], ys[m])  # n,3
        t, n = hits.t[m], hits.normal[m]
        pts = view.center + t[:, None] * d  # n,3
        dn = np.linalg.norm(d, axis=1)
        cos = np.abs(np.einsum("ij,ij->i", n, d)) / dn
        footprint = (t * dn / view.K[0, 0] / np.sqrt(np.maximum(cos, 0.1))).astype(np.float32)
        rgb[m] = shade(scene, pts, n, hits.prim[m], footprint)
    return rgb


def render_view(scene: SyntheticScene, view: View, ss: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render one view -> (rgb (H,W,3) uint8, depth (H,W) float32 z-depth with 0 = no surface,
    normal (H,W,3) float32 world-frame unit normals facing the camera, 0 = no surface).

    Colour: one sample at each pixel centre; pixels at silhouettes and creases get the mean of
    ``ss x ss`` supersamples instead (adaptive supersampling; the texture itself is prefiltered)."""
    H, W = view.height, view.width
    centre = cast_grid(scene, view, 1)
    hit = np.isfinite(centre.t)
    depth = np.where(hit, centre.t, 0.0).astype(np.float32)
    normal = np.where(hit[..., None], centre.normal, 0.0).astype(np.float32)

    gx, gy = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rgb = _colour(scene, view, gx.ravel(), gy.ravel(),
                  Hits(centre.t.ravel(), centre.normal.reshape(-1, 3), centre.prim.ravel())).reshape(H, W, 3)
    edge = _edge_pixels(centre)
    if ss > 1 and edge.any():
        ey, ex = np.nonzero(edge)
        off = (np.arange(ss) + 0.5) / ss - 0.5
        ox, oy = np.meshgrid(off, off)
        xs = (ex[:, None] + ox.ravel()).ravel()  # E*ss*ss
        ys = (ey[:, None] + oy.ravel()).ravel()
        sub = cast_pixels(scene, view, xs, ys)
        rgb[ey, ex] = _colour(scene, view, xs, ys, sub).reshape(len(ex), ss * ss, 3).mean(1)
    return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8), depth, normal
