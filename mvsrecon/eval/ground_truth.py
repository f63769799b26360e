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


def camera_visibility(points: np.ndarray, cam: dict, depth: np.ndarray, *, rel_tol: float = 0.002,
                      abs_tol: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Which points (N,3) one camera sees by its ground-truth depth map, and where.

    ``cam`` is a dict with ``K`` (3,3, top-left pixel centre at 0), ``T`` (4,4 world-to-camera),
    ``width`` and ``height``; ``depth`` its (H,W) z-depth map. A point is seen when it projects
    inside the image in front of the camera and its depth lies within the depths of the four
    pixels around it, widened by ``rel_tol`` (relative) and ``abs_tol``. Returns (seen (N,) bool,
    xy (N,2) its pixel position, NaN where it is behind the camera).
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    K, T = np.asarray(cam["K"], float), np.asarray(cam["T"], float)
    w, h = int(cam["width"]), int(cam["height"])
    X = pts @ T[:3, :3].T + T[:3, 3]  # N,3 camera frame
    z = X[:, 2]
    front = z > 0
    xy = np.full((len(pts), 2), np.nan)
    uv = X[front] @ K.T
    xy[front] = uv[:, :2] / uv[:, 2:3]
    x, y = xy[:, 0], xy[:, 1]
    with np.errstate(invalid="ignore"):
        inside = front & (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    idx = np.flatnonzero(inside)
    x, y, zz = x[idx], y[idx], z[idx]
    depth = np.asarray(depth, np.float64)
    x0 = np.clip(np.floor(x).astype(np.int64), 0, max(w - 2, 0))
    y0 = np.clip(np.floor(y).astype(np.int64), 0, max(h - 2, 0))
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    corners = np.stack([depth[y0, x0], depth[y0, x1], depth[y1, x0], depth[y1, x1]])  # 4,M
    valid = (corners > 0).all(axis=0)
    lo = corners.min(axis=0) * (1 - rel_tol) - abs_tol
    hi = corners.max(axis=0) * (1 + rel_tol) + abs_tol
    seen = np.zeros(len(pts), bool)
    seen[idx[valid & (zz >= lo) & (zz <= hi)]] = True
    return seen, xy


def visible_mask(points: np.ndarray, cameras: list[dict], depth_for, *, rel_tol: float = 0.002,
                 abs_tol: float = 0.0, min_views: int = 1) -> np.ndarray:
    """(N,) bool: the points (N,3) that at least ``min_views`` cameras see, according to their
    ground-truth depth maps (``depth_for(name)`` -> that camera's (H,W) z-depth map; the rule of
    :func:`camera_visibility`, ``cameras`` its dicts with a ``name``)."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    count = np.zeros(len(pts), np.int64)
    for cam in cameras:
        todo = np.nonzero(count < min_views)[0]
        if todo.size == 0:
            break
        seen, _ = camera_visibility(pts[todo], cam, depth_for(cam["name"]), rel_tol=rel_tol, abs_tol=abs_tol)
        count[todo[seen]] += 1
    return count >= min_views


def depth_from_mesh(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, T: np.ndarray,
                    width: int, height: int) -> np.ndarray:
    """(height,width) float32 z-depth of a triangle mesh seen by a pinhole camera (0 = no hit).

    vertices (V,3), faces (F,3), K (3,3) with the top-left pixel centre at 0, T (4,4)
    world-to-camera; rays through pixel centres are cast with open3d's RaycastingScene.
    """
    import torch  # noqa: PLC0415

    from ..geometry.camera import backproject  # noqa: PLC0415
    from ..utils.lazy import import_open3d

    o3d = import_open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(faces, np.uint32)))
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64),
                            indexing="ij")
    T = np.asarray(T, np.float64)
    ends = backproject(xs.ravel(), ys.ravel(), torch.ones(xs.numel(), dtype=torch.float64),
                       torch.as_tensor(np.asarray(K, np.float64)), torch.as_tensor(T)).numpy()  # HW,3 at z = 1
    origin = -T[:3, :3].T @ T[:3, 3]  # the camera centre
    dirs = ends - origin  # HW,3, length = depth scale (z = 1 in the camera)
    rays = np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()  # HW: ray parameter = z-depth
    depth = np.where(np.isfinite(hit), hit, 0.0).reshape(height, width)
    return depth.astype(np.float32)
