"""Ground-truth surfaces: uniform sampling of triangle meshes and exact point-to-mesh distances."""
from __future__ import annotations

import numpy as np


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """vertices (V,3), faces (F,3) -> (F,) triangle areas."""
    v = np.asarray(vertices, np.float64)
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_mesh(vertices: np.ndarray, faces: np.ndarray, n: int, *, seed: int = 0) -> np.ndarray:
    """``n`` points uniformly distributed over the surface of a triangle mesh (seeded) -> (n,3) float64.

    Triangles are drawn with probability proportional to their area, points inside a triangle
    with the square-root barycentric rule (uniform in the triangle).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    areas = triangle_areas(v, f)
    total = areas.sum()
    if n <= 0 or total <= 0:
        return np.zeros((0, 3))
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(f), size=n, p=areas / total)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    a, b, c = v[f[tri, 0]], v[f[tri, 1]], v[f[tri, 2]]
    return (1 - s)[:, None] * a + (s * (1 - r2))[:, None] * b + (s * r2)[:, None] * c


def mesh_distances(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact distance from each point (N,3) to the closest point of a triangle mesh -> (N,) float64.

    Uses open3d's RaycastingScene (float32 internally); raises DependencyError without open3d.
    """
    from ..utils.lazy import import_open3d

    o3d = import_open3d()
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0)
    # centre the coordinates so that float32 keeps its precision far from the origin
    origin = np.asarray(vertices, np.float64).mean(axis=0)
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor((np.asarray(vertices, np.float64) - origin).astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(np.asarray(faces, np.int32))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    query = o3d.core.Tensor((points - origin).astype(np.float32))
    return scene.compute_distance(query).numpy().astype(np.float64)
