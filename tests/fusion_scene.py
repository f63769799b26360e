"""A tiny analytic depth workspace for the fusion tests: the ground plane z = 0 seen from above.

Cameras stand on a circle at height ``height`` and look at the origin; their depth maps are
exact ray-plane intersections, their normals the plane normal in the camera frame, their
images a smooth colour function of the world point (so every view sees the same colour at
the same surface point). ``make_workspace`` writes the depth-workspace layout that fusion reads
(``depth/``, ``confidence/``, ``normal/`` and ``images/``) and returns the in-memory Scene.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from mvsrecon.io.images import write_image
from mvsrecon.io.pfm import write_pfm
from mvsrecon.scene.model import Scene, View
from mvsrecon.synthetic.scene import look_at

WIDTH, HEIGHT, FOCAL = 64, 48, 60.0


def plane_views(n: int = 8, radius: float = 0.8, height: float = 3.0) -> list[View]:
    K = np.array([[FOCAL, 0, (WIDTH - 1) / 2], [0, FOCAL, (HEIGHT - 1) / 2], [0, 0, 1.0]])
    views = []
    for i in range(n):
        a = 2 * np.pi * i / n
        c = np.array([radius * np.cos(a), radius * np.sin(a), height])
        views.append(View(name=f"{i:04d}.png", image_path=Path("images") / f"{i:04d}.png", width=WIDTH,
                          height=HEIGHT, K=K, T=look_at(c, np.zeros(3), np.array([0.0, 1.0, 0.0]))))
    for i, v in enumerate(views):  # every other view is a source, nearest first
        d = [np.linalg.norm(v.center - w.center) for w in views]
        v.sources = [(j, 1.0 / (1e-9 + d[j])) for j in np.argsort(d) if j != i]
    return views


def colour(points: np.ndarray) -> np.ndarray:
    """(N,3) world points -> (N,3) float RGB in [0,255], smooth in x and y."""
    x, y = points[:, 0], points[:, 1]
    return np.stack([128 + 100 * np.sin(2.0 * x), 128 + 100 * np.cos(1.5 * y), 128 + 60 * np.sin(x + y)], 1)


def plane_depth(view: View) -> tuple[np.ndarray, np.ndarray]:
    """Exact z-depth (H,W) of the plane z = 0 in ``view`` and the world points (H,W,3)."""
    ys, xs = np.mgrid[0:view.height, 0:view.width].astype(np.float64)
    rays = np.linalg.inv(view.K) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])  # 3,N (z = 1)
    dirs = view.R.T @ rays  # 3,N world
    c = view.center
    t = -c[2] / dirs[2]  # the ray parameter is the z-depth because the camera ray has z = 1
    pts = c[:, None] + dirs * t
    depth = np.where(t > 0, t, 0.0).reshape(view.height, view.width)
    return depth, pts.T.reshape(view.height, view.width, 3)


def make_workspace(root: Path, n: int = 8, *, noise: float = 0.0, outliers: float = 0.0, seed: int = 0,
                   confidence: str = "ones", normals: bool = True) -> tuple[Scene, list[np.ndarray]]:
    """Write an analytic depth workspace under ``root``.

    noise: relative Gaussian depth noise (sigma); outliers: fraction of pixels whose depth is
    replaced by a gross error (factor in [0.6, 0.93] or [1.07, 1.6]); confidence: 'ones', or
    'noise' (high where the depth error is small: exp(-|rel err| / (2 noise)), outliers ~0.1).
    Returns the scene and the outlier masks (H,W) bool of its views.
    """
    rng = np.random.default_rng(seed)
    views = plane_views(n)
    outlier_masks = []
    for sub in ("depth", "confidence", "normal", "images"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for v in views:
        depth, pts = plane_depth(v)
        img = np.clip(colour(pts.reshape(-1, 3)).reshape(v.height, v.width, 3), 0, 255).round().astype(np.uint8)
        write_image(root / v.image_path, img)
        rel = rng.normal(0.0, noise, depth.shape) if noise > 0 else np.zeros(depth.shape)
        out = rng.random(depth.shape) < outliers
        factor = np.where(rng.random(depth.shape) < 0.5, rng.uniform(0.6, 0.93, depth.shape),
                          rng.uniform(1.07, 1.6, depth.shape))
        rel = np.where(out, factor - 1.0, rel)
        noisy = (depth * (1.0 + rel)).astype(np.float32)
        write_pfm(root / "depth" / f"{v.name}.pfm", noisy)
        if confidence == "noise" and noise > 0:
            cmap = np.exp(-np.abs(rel) / (2 * noise))
            cmap = np.where(out, rng.uniform(0.0, 0.2, depth.shape), cmap)
        else:
            cmap = np.ones(depth.shape)
        write_pfm(root / "confidence" / f"{v.name}.pfm", cmap.astype(np.float32))
        if normals:
            n_cam = (v.R @ np.array([0.0, 0.0, 1.0])).astype(np.float32)
            write_pfm(root / "normal" / f"{v.name}.pfm", np.broadcast_to(n_cam, (*depth.shape, 3)).copy())
        outlier_masks.append(out)
    return Scene(views=views, root=root), outlier_masks
