"""Poisson meshing of a sampled sphere (open3d) and the mesh command."""
from __future__ import annotations

import numpy as np
import pytest

from mvsrecon.errors import InputError
from mvsrecon.io.ply import read_ply, write_ply


def _hemisphere(n: int = 6000, seed: int = 0):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v[:, 2] = np.abs(v[:, 2])  # an open surface: Poisson closes it, trimming removes the cap
    rgb = np.tile(np.array([[200, 40, 10]], np.uint8), (n, 1))
    return v * 2.0, v.copy(), rgb


@pytest.fixture
def o3d_ok():
    from mvsrecon.errors import DependencyError
    from mvsrecon.utils.lazy import import_open3d

    try:
        import_open3d()
    except DependencyError as e:
        pytest.skip(str(e))


def test_poisson_mesh_of_a_hemisphere(tmp_path, o3d_ok):
    from mvsrecon.mesh import poisson_mesh

    xyz, normals, rgb = _hemisphere()
    write_ply(tmp_path / "cloud.ply", xyz, rgb=rgb, normals=normals)
    untrimmed = poisson_mesh(tmp_path / "cloud.ply", tmp_path / "full.ply", depth=6, trim=0.0)
    r = poisson_mesh(tmp_path / "cloud.ply", depth=6, trim=0.2)
    assert r.path == tmp_path / "mesh.ply" and not r.estimated_normals
    mesh = read_ply(r.path)
    assert len(mesh["faces"]) == r.faces > 1000 and r.trimmed_vertices > 0
    assert r.vertices < untrimmed.vertices
    radius = np.linalg.norm(mesh["xyz"], axis=1)
    assert np.median(np.abs(radius - 2.0)) < 0.05  # on the sphere
    # trimming removes the unsupported lower half that Poisson invents
    full = read_ply(untrimmed.path)
    assert (full["xyz"][:, 2] < -0.5).mean() > (mesh["xyz"][:, 2] < -0.5).mean()
    assert np.abs(mesh["rgb"].astype(int) - [200, 40, 10]).max() <= 2  # colours carried over


def test_mesh_without_normals_estimates_them(tmp_path, o3d_ok):
    from mvsrecon.mesh import poisson_mesh

    xyz, _, _ = _hemisphere(3000)
    write_ply(tmp_path / "cloud.ply", xyz)
    r = poisson_mesh(tmp_path / "cloud.ply", tmp_path / "m.ply", depth=5, trim=0.1)
    assert r.estimated_normals and r.faces > 100


def test_mesh_bad_options(tmp_path):
    from mvsrecon.mesh import mesh_arrays, poisson_mesh

    xyz, normals, _ = _hemisphere(100)
    with pytest.raises(InputError, match="--trim"):
        mesh_arrays(xyz, normals, trim=1.0)
    with pytest.raises(InputError, match="--depth"):
        mesh_arrays(xyz, normals, depth=0)
    with pytest.raises(InputError, match="at least 10"):
        mesh_arrays(xyz[:5], normals[:5])
    write_ply(tmp_path / "c.ply", xyz)
    with pytest.raises(InputError, match="overwrite its input"):
        poisson_mesh(tmp_path / "c.ply", tmp_path / "c.ply")
