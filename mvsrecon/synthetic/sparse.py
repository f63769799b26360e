"""Sparse ground-truth points, as an SfM model would hold them.

Points are sampled on the surfaces seen by each view (exact ray hits through random
sub-pixel positions) and observed in every view that truly sees them: inside the image, in
front of the camera, not occluded (the view's own first hit along the ray to the point is
the point itself, which is what the GT depth of that view says) and not seen at a grazing
angle. Points observed by fewer than two views are dropped.
"""
from __future__ import annotations

import numpy as np

from .primitives import rowmul
from .render import cast_pixels, ray_dirs
from .scene import SyntheticScene

GRAZING_COS = 0.15
"""Observations whose viewing ray makes a cosine below this with the surface are dropped."""


def project(view, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """points (N,3) world -> pixels (N,2) (our convention) and z-depth (N,) in ``view``."""
    cam = rowmul(points, view.R.T) + view.t  # N,3
    z = cam[:, 2]
    pix = rowmul(cam, view.K.T)  # N,3
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = pix[:, :2] / pix[:, 2:3]
    return xy, z


def visible_in(scene: SyntheticScene, view, points: np.ndarray, normals: np.ndarray,
               rel_tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Which surface points (N,3) with normals (N,3) ``view`` truly sees -> (mask (N,), pixels (N,2))."""
    xy, z = project(view, points)
    W, H = view.width, view.height
    inside = (z > 0) & (xy[:, 0] >= -0.5) & (xy[:, 0] < W - 0.5) & (xy[:, 1] >= -0.5) & (xy[:, 1] < H - 0.5)
    mask = np.zeros(len(points), bool)
    idx = np.nonzero(inside)[0]
    if len(idx):
        hits = cast_pixels(scene, view, xy[idx, 0], xy[idx, 1])
        unoccluded = hits.t >= z[idx] * (1 - rel_tol)
        ray = points[idx] - view.center  # n,3
        cos = np.abs(np.einsum("ij,ij->i", ray, normals[idx])) / np.linalg.norm(ray, axis=1)
        mask[idx] = unoccluded & (cos >= GRAZING_COS)
    return mask, xy


def sample_points(scene: SyntheticScene, images: list[np.ndarray], per_view: int, rng: np.random.Generator):
    """Sample ``per_view`` surface points from each view and find where they are seen.

    images: the rendered (H,W,3) uint8 views (for point colours). Returns points (P,3)
    float64, colours (P,3) uint8 and ``obs`` (P,V) bool: which views observe which point.
    """
    pts, nrm, cols = [], [], []
    for view, img in zip(scene.views, images):
        xs = rng.uniform(-0.5, view.width - 0.5, per_view)
        ys = rng.uniform(-0.5, view.height - 0.5, per_view)
        hits = cast_pixels(scene, view, xs, ys)
        ok = np.isfinite(hits.t)
        d = ray_dirs(view, xs[ok], ys[ok])  # n,3
        pts.append(view.center + hits.t[ok, None] * d)
        nrm.append(hits.normal[ok])
        xi = np.clip(np.rint(xs[ok]).astype(int), 0, view.width - 1)
        yi = np.clip(np.rint(ys[ok]).astype(int), 0, view.height - 1)
        cols.append(img[yi, xi])
    points, normals, colours = np.concatenate(pts), np.concatenate(nrm), np.concatenate(cols)
    obs = np.stack([visible_in(scene, v, points, normals)[0] for v in scene.views], 1)  # P,V
    keep = obs.sum(1) >= 2
    return points[keep], colours[keep].astype(np.uint8), obs[keep]
