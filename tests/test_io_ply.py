from __future__ import annotations

import numpy as np
import pytest

from mvsrecon.errors import FormatError, InputError
from mvsrecon.io.ply import read_ply, write_mesh_ply, write_ply


def _cloud(n=50, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    return xyz, rgb, normals


def test_point_cloud_round_trip_with_extras(tmp_path):
    xyz, rgb, normals = _cloud()
    conf = np.linspace(0, 1, len(xyz)).astype(np.float32)
    views = np.arange(len(xyz)) % 7
    write_ply(tmp_path / "p.ply", xyz, rgb, normals, extra={"confidence": conf, "views": views})
    d = read_ply(tmp_path / "p.ply")
    assert set(d) == {"xyz", "rgb", "normals", "confidence", "views"}
    np.testing.assert_array_equal(d["xyz"], xyz)
    np.testing.assert_array_equal(d["rgb"], rgb)
    np.testing.assert_array_equal(d["normals"], normals)
    np.testing.assert_array_equal(d["confidence"], conf)
    assert d["views"].dtype == np.uint8
    np.testing.assert_array_equal(d["views"], views)


def test_header_uses_colmap_names_and_types(tmp_path):
    xyz, rgb, normals = _cloud(3)
    write_ply(tmp_path / "p.ply", xyz, rgb, normals, extra={"confidence": np.ones(3)})
    data = (tmp_path / "p.ply").read_bytes()
    header = data[: data.index(b"end_header\n") + len(b"end_header\n")].decode()
    props = [line for line in header.splitlines() if line.startswith("property")]
    assert props == [f"property float {n}" for n in ("x", "y", "z", "nx", "ny", "nz")] + \
        [f"property uchar {n}" for n in ("red", "green", "blue")] + ["property float confidence"]
    assert "format binary_little_endian 1.0" in header
    assert len(data) - len(header) == 3 * (6 * 4 + 3 + 4)  # packed rows, no padding


def test_xyz_only_and_empty(tmp_path):
    xyz, _, _ = _cloud(4)
    write_ply(tmp_path / "a.ply", xyz)
    assert set(read_ply(tmp_path / "a.ply")) == {"xyz"}
    write_ply(tmp_path / "e.ply", np.zeros((0, 3)), rgb=np.zeros((0, 3), np.uint8))
    d = read_ply(tmp_path / "e.ply")
    assert d["xyz"].shape == (0, 3) and d["rgb"].shape == (0, 3)


def test_mesh_round_trip(tmp_path):
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    rgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 9, 9]], np.uint8)
    write_mesh_ply(tmp_path / "m.ply", verts, faces, rgb)
    d = read_ply(tmp_path / "m.ply")
    np.testing.assert_array_equal(d["xyz"], verts)
    np.testing.assert_array_equal(d["rgb"], rgb)
    assert d["faces"].dtype == np.int32
    np.testing.assert_array_equal(d["faces"], faces)
    with pytest.raises(ValueError):
        write_mesh_ply(tmp_path / "bad.ply", verts, [[0, 1, 4]])


def test_reads_ascii_mesh_with_quads_and_extra_elements(tmp_path):
    text = """ply
format ascii 1.0
comment hand made
element vertex 4
property double x
property double y
property double z
property uchar r
property uchar g
property uchar b
property float quality
element face 2
property list uchar int vertex_index
element edge 1
property int vertex1
property int vertex2
end_header
0 0 0 1 2 3 0.5
1 0 0 4 5 6 0.25
1 1 0 7 8 9 1
0 1 0 10 11 12 2
4 0 1 2 3
3 0 2 3
0 1
"""
    (tmp_path / "a.ply").write_text(text)
    d = read_ply(tmp_path / "a.ply")
    assert d["xyz"].dtype == np.float64
    np.testing.assert_array_equal(d["xyz"][2], [1, 1, 0])
    np.testing.assert_array_equal(d["rgb"][3], [10, 11, 12])
    np.testing.assert_array_equal(d["quality"], np.array([0.5, 0.25, 1, 2], np.float32))
    np.testing.assert_array_equal(d["faces"], [[0, 1, 2], [0, 2, 3], [0, 2, 3]])


def test_reads_big_endian_with_varying_face_lists(tmp_path):
    verts = np.arange(15, dtype=">f4").reshape(5, 3)
    header = ("ply\nformat binary_big_endian 1.0\nelement vertex 5\nproperty float x\n"
              "property float y\nproperty float z\nelement face 2\n"
              "property list uchar int vertex_indices\nend_header\n").encode()
    faces = (bytes([3]) + np.array([0, 1, 2], ">i4").tobytes()
             + bytes([4]) + np.array([0, 2, 3, 4], ">i4").tobytes())
    (tmp_path / "be.ply").write_bytes(header + verts.tobytes() + faces)
    d = read_ply(tmp_path / "be.ply")
    np.testing.assert_array_equal(d["xyz"], verts.astype(np.float32))
    np.testing.assert_array_equal(d["faces"], [[0, 1, 2], [0, 2, 3], [0, 3, 4]])


def test_readable_by_open3d(tmp_path):
    from mvsrecon.utils.lazy import import_open3d

    o3d = import_open3d()
    xyz, rgb, normals = _cloud(20)
    write_ply(tmp_path / "p.ply", xyz, rgb, normals, extra={"confidence": np.ones(20)})
    pcd = o3d.io.read_point_cloud(str(tmp_path / "p.ply"))
    np.testing.assert_allclose(np.asarray(pcd.points), xyz, atol=1e-6)
    np.testing.assert_allclose(np.asarray(pcd.colors), rgb / 255.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(pcd.normals), normals, atol=1e-6)
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    write_mesh_ply(tmp_path / "m.ply", verts, [[0, 1, 2]])
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "m.ply"))
    np.testing.assert_array_equal(np.asarray(mesh.triangles), [[0, 1, 2]])


def test_readable_by_colmap(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    xyz, rgb, normals = _cloud(10)
    write_ply(tmp_path / "p.ply", xyz, rgb, normals, extra={"views": np.full(10, 3)})
    rec = pycolmap.Reconstruction()
    rec.import_PLY(str(tmp_path / "p.ply"))  # COLMAP's own ReadPly
    points = [p for _, p in sorted(rec.points3D.items())]
    np.testing.assert_allclose([p.xyz for p in points], xyz, atol=1e-6)
    np.testing.assert_array_equal([p.color for p in points], rgb)


def test_bad_files(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_ply(tmp_path / "none.ply")
    (tmp_path / "a.ply").write_bytes(b"solid stl\n")
    with pytest.raises(FormatError, match="not a PLY"):
        read_ply(tmp_path / "a.ply")
    xyz, rgb, _ = _cloud(10)
    write_ply(tmp_path / "p.ply", xyz, rgb)
    (tmp_path / "cut.ply").write_bytes((tmp_path / "p.ply").read_bytes()[:-5])
    with pytest.raises(FormatError, match="truncated") as e:
        read_ply(tmp_path / "cut.ply")
    assert e.value.path == tmp_path / "cut.ply"
    (tmp_path / "h.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex x\nend_header\n")
    with pytest.raises(FormatError, match="line 3"):
        read_ply(tmp_path / "h.ply")
    (tmp_path / "noxyz.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\n"
                                         b"property float a\nend_header\n1\n")
    with pytest.raises(FormatError, match="x, y, z"):
        read_ply(tmp_path / "noxyz.ply")
    with pytest.raises(ValueError):
        write_ply(tmp_path / "w.ply", xyz, rgb.astype(np.float32))


def test_reads_files_written_by_open3d(tmp_path):
    from mvsrecon.utils.lazy import import_open3d

    o3d = import_open3d()
    xyz, rgb, normals = _cloud(12)
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(xyz.astype(np.float64))
    pcd.colors = o3d.utility.Vector3dVector(rgb / 255.0)
    pcd.normals = o3d.utility.Vector3dVector(normals.astype(np.float64))
    for ascii_ in (False, True):
        o3d.io.write_point_cloud(str(tmp_path / "o.ply"), pcd, write_ascii=ascii_)
        d = read_ply(tmp_path / "o.ply")
        atol = 1e-5 if ascii_ else 1e-7  # open3d's ascii keeps 6 significant digits
        np.testing.assert_allclose(d["xyz"], xyz, atol=atol)
        np.testing.assert_array_equal(d["rgb"], rgb)
        np.testing.assert_allclose(d["normals"], normals, atol=atol)
    box = o3d.geometry.TriangleMesh.create_box()
    o3d.io.write_triangle_mesh(str(tmp_path / "box.ply"), box)
    d = read_ply(tmp_path / "box.ply")
    np.testing.assert_array_equal(d["faces"], np.asarray(box.triangles))
    np.testing.assert_allclose(d["xyz"], np.asarray(box.vertices))


def test_vis_file_layout_is_colmaps(tmp_path):
    import struct

    from mvsrecon.io.vis import read_vis, vis_path, write_vis

    path = write_vis(vis_path(tmp_path / "f.ply"), np.array([2, 0, 1]), np.array([3, 4, 7]))
    assert path.name == "f.ply.vis"
    # uint64 point count, then per point uint32 count and that many uint32 image indices
    assert path.read_bytes() == struct.pack("<Q", 3) + struct.pack("<6I", 2, 3, 4, 0, 1, 7)
    assert [v.tolist() for v in read_vis(path)] == [[3, 4], [], [7]]
    (tmp_path / "bad.vis").write_bytes(path.read_bytes()[:-4])
    with pytest.raises(FormatError, match="truncated"):
        read_vis(tmp_path / "bad.vis")
