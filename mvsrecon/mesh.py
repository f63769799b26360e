"""Meshing a fused cloud: screened Poisson reconstruction (open3d) with density trimming.

Poisson extrapolates a closed surface over holes; the vertices it places far from any input
point have a low *density* (the octree depth of the samples that support them). Trimming
removes the vertices in the lowest ``trim`` quantile of density, and the faces using them.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .utils.limits import check_float, check_int


@dataclass
class MeshResult:
    """What :func:`poisson_mesh` wrote."""

    path: Path
    vertices: int
    faces: int
    trimmed_vertices: int
    """Vertices removed by density trimming."""
    points: int
    """Input points."""
    estimated_normals: bool
    """True when the cloud had no normals and they were estimated (and oriented) from neighbours."""
    seconds: float


def default_mesh_output(cloud: str | Path) -> Path:
    return Path(cloud).with_name("mesh.ply")


def check_mesh_options(depth: int, trim: float) -> None:
    """InputError naming the flag for a Poisson depth or trim quantile that cannot work."""
    check_int("--depth", depth, 1, 16, fix="9 suits most scenes; 10-11 for detail")
    check_float("--trim", trim, 0, 1, high_open=True, fix="0.05 removes the 5 % least supported vertices")


def mesh_arrays(xyz: np.ndarray, normals: np.ndarray | None = None, rgb: np.ndarray | None = None, *,
                depth: int = 9, trim: float = 0.05, scale: float = 1.1, threads: int = -1):
    """Screened Poisson surface of points xyz (N,3) with normals (N,3) (estimated when None), colours rgb (N,3) uint8.

    Returns (vertices (V,3) float64, faces (F,3) int64, colours (V,3) uint8 or None, trimmed count,
    whether normals were estimated).
    """
    from .utils.lazy import import_open3d

    check_mesh_options(depth, trim)
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    if len(xyz) < 10:
        raise InputError(f"the cloud has {len(xyz)} points; Poisson meshing needs at least 10")
    o3d = import_open3d()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    estimated = normals is None or not np.isfinite(normals).all() or np.abs(normals).sum() == 0
    if not estimated:
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    else:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=20))
        pcd.orient_normals_consistent_tangent_plane(10)
    if rgb is not None:
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(rgb, np.float64) / 255.0)
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        pcd, depth=depth, scale=scale, linear_fit=False, n_threads=threads)
    density = np.asarray(density)
    trimmed = 0
    if trim > 0 and len(density):
        drop = density < np.quantile(density, trim)
        trimmed = int(drop.sum())
        mesh.remove_vertices_by_mask(drop)
    mesh.remove_unreferenced_vertices()
    vertices = np.asarray(mesh.vertices)
    faces = np.asarray(mesh.triangles).astype(np.int64)
    colours = None
    if mesh.has_vertex_colors():
        colours = np.clip(np.round(np.asarray(mesh.vertex_colors) * 255), 0, 255).astype(np.uint8)
    return vertices, faces, colours, trimmed, estimated


def poisson_mesh(cloud: str | Path, out: str | Path | None = None, *, depth: int = 9, trim: float = 0.05,
                 threads: int = -1) -> MeshResult:
    """Mesh the PLY cloud ``cloud`` (screened Poisson, open3d) into the PLY mesh ``out`` (atomic)."""
    from .io.ply import read_ply, write_mesh_ply

    check_mesh_options(depth, trim)
    t0 = time.perf_counter()
    cloud = Path(cloud)
    out = Path(out) if out is not None else default_mesh_output(cloud)
    if out.resolve() == cloud.resolve():
        raise InputError("the mesh would overwrite its input cloud", out, "choose another --out")
    data = read_ply(cloud)
    vertices, faces, colours, trimmed, estimated = mesh_arrays(
        data["xyz"], data.get("normals"), data.get("rgb"), depth=depth, trim=trim, threads=threads)
    write_mesh_ply(out, vertices, faces, rgb=colours)
    return MeshResult(path=out, vertices=len(vertices), faces=len(faces), trimmed_vertices=trimmed,
                      points=len(data["xyz"]), estimated_normals=estimated, seconds=time.perf_counter() - t0)
