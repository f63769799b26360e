"""The ground-truth triangle mesh: every primitive's visible surface, tessellated."""
from __future__ import annotations

import numpy as np

from .scene import SyntheticScene

MESH_TOLERANCE = 1e-5
"""Tessellation tolerance as a fraction of the scene's bounding-box diagonal: curved surfaces
are within about this distance of their mesh (planar ones exactly on it)."""


def scene_mesh(scene: SyntheticScene, rel_tol: float = MESH_TOLERANCE) -> tuple[np.ndarray, np.ndarray, float]:
    """The scene's surfaces as one mesh -> vertices (V,3) float64, faces (F,3) int64 and the
    absolute tolerance used. Faces that rest on another surface (box bottoms on the ground,
    ...) are left out; surfaces hidden behind others are kept."""
    lo, hi = scene.aabb()
    tol = rel_tol * float(np.linalg.norm(hi - lo))
    verts, faces, n = [], [], 0
    for p in scene.primitives:
        v, f = p.tessellate(tol)
        verts.append(v)
        faces.append(f + n)
        n += len(v)
    return np.concatenate(verts), np.concatenate(faces), tol
