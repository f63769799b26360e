"""The synthetic ground-truth generator: determinism, exact and mutually consistent GT.

Every later quality test trusts these scenes, so the checks here are strict: reprojection
through GT depth closes to a small fraction of a pixel, normals agree with depth, the mesh
holds the depth surfaces, sparse points are seen where the GT depth says they are.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from mvsrecon.errors import InputError, StageConfigError, WorkspaceError
from mvsrecon.io.images import read_image
from mvsrecon.io.pfm import read_pfm
from mvsrecon.io.ply import read_ply
from mvsrecon.synthetic import SyntheticConfig, build_scene, run_synthetic
from mvsrecon.synthetic.primitives import Box, Cylinder, Quad, Sphere
from mvsrecon.synthetic.render import cast_pixels, ray_dirs, render_view

SIZE = (200, 150)
VIEWS = 6


def _render(out: Path, size=(48, 32), overwrite=False, **options) -> Path:
    run_synthetic(SyntheticConfig(width=size[0], height=size[1], **options), out, overwrite=overwrite)
    return out


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Path:
    return _render(tmp_path_factory.mktemp("syn") / "objects", seed=0, views=VIEWS, size=SIZE)


@pytest.fixture(scope="module")
def gt(ws):
    return _load_gt(ws)


def _load_gt(ws: Path):
    """scene.json and, per camera, K, T, GT depth and normals and the image."""
    info = json.loads((ws / "gt" / "scene.json").read_text())
    cams = []
    for c in info["cameras"]:
        cams.append({
            "name": c["name"], "K": np.array(c["K"]), "T": np.array(c["T"]),
            "depth": read_pfm(ws / "gt" / "depth" / f"{c['name']}.pfm"),
            "normal": read_pfm(ws / "gt" / "normal" / f"{c['name']}.pfm"),
            "image": read_image(ws / "images" / c["name"]),
        })
    return info, cams


def backproject(cam, x, y, z):
    """Pixels (N,) with z-depths (N,) -> world points (N,3)."""
    pix = np.stack([x, y, np.ones_like(x)], 1).astype(np.float64)
    pc = pix @ np.linalg.inv(cam["K"]).T * z[:, None]
    R, t = cam["T"][:3, :3], cam["T"][:3, 3]
    return (pc - t) @ R


def project(cam, X):
    """World points (N,3) -> pixels (N,2), z (N,)."""
    pc = X @ cam["T"][:3, :3].T + cam["T"][:3, 3]
    p = pc @ cam["K"].T
    return p[:, :2] / p[:, 2:3], pc[:, 2]


def bilinear(depth, xy, ring: int = 0):
    """Bilinear depth at xy (N,2), and whether the 4 neighbours (and ``ring`` more pixels
    around them) are valid and on one smooth surface (depths within 1 %)."""
    H, W = depth.shape
    x0 = np.floor(xy[:, 0]).astype(int)
    y0 = np.floor(xy[:, 1]).astype(int)
    inside = (x0 >= ring) & (y0 >= ring) & (x0 < W - 1 - ring) & (y0 < H - 1 - ring)
    x0, y0 = np.clip(x0, ring, W - 2 - ring), np.clip(y0, ring, H - 2 - ring)
    fx, fy = xy[:, 0] - x0, xy[:, 1] - y0
    d = np.stack([depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]], 1).astype(np.float64)
    val = (d[:, 0] * (1 - fx) + d[:, 1] * fx) * (1 - fy) + (d[:, 2] * (1 - fx) + d[:, 3] * fx) * fy
    o = np.arange(-ring, 2 + ring)
    win = depth[y0[:, None, None] + o[None, :, None], x0[:, None, None] + o[None, None, :]].reshape(len(xy), -1)
    smooth = inside & (win.min(1) > 0) & (win.max(1) < win.min(1) * 1.01)
    return val, smooth


# --------------------------------------------------------------------------- primitives


def test_primitive_intersections_match_hand_values():
    o = np.array([0.0, 0.0, -5.0])
    d = np.array([[0, 0, 1.0], [0, 0.1, 1.0], [1.0, 0, 0]])
    t, n = Sphere(center=[0, 0, 0], radius=1.0).intersect(o, d)
    assert t[0] == pytest.approx(4.0) and np.allclose(n[0], [0, 0, -1])
    assert t[1] == pytest.approx((10 - np.sqrt(100 - 4 * 1.01 * 24)) / (2 * 1.01))  # 1.01 t^2 - 10 t + 24 = 0
    assert np.allclose(n[1], o + t[1] * d[1]) and np.isinf(t[2])
    t, n = Box(center=[0, 0, 0], half=[1, 2, 3]).intersect(o, d)
    assert t[0] == pytest.approx(2.0) and np.allclose(n[0], [0, 0, -1])
    assert t[1] == pytest.approx(2.0) and np.isinf(t[2])
    # a rotated box: 45 degrees about z, seen along x, hits its edge at x = -sqrt(2)
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    tb, _ = Box(center=[0, 0, 0], half=[1, 1, 1], rot=[[c, -s, 0], [s, c, 0], [0, 0, 1]]).intersect(
        np.array([-5.0, 0, 0]), np.array([[1.0, 0, 0]]))
    assert tb[0] == pytest.approx(5 - np.sqrt(2))
    cyl = Cylinder(center=[0, 0, 0], radius=1.0, half_height=2.0)
    t, n = cyl.intersect(np.array([-5.0, 0, 0]), np.array([[1.0, 0, 0], [1.0, 0, 0.2], [1.0, 0, 2.0]]))
    assert t[0] == pytest.approx(4.0) and np.allclose(n[0], [-1, 0, 0])
    assert np.isinf(t[2])
    t, n = cyl.intersect(np.array([0.2, 0, 5.0]), np.array([[0, 0, -1.0]]))
    assert t[0] == pytest.approx(3.0) and np.allclose(n[0], [0, 0, 1])
    t, n = Quad(center=[0, 0, 0], u=[1, 0, 0], v=[0, 1, 0], half=[1, 1]).intersect(
        np.array([0, 0, 2.0]), np.array([[0.4, 0, -1.0], [0.6, 0, -1.0]]))
    assert t[0] == pytest.approx(2.0) and np.isinf(t[1])


def _surface_distance(prim, p):
    """Distance-like residual of points p (N,3) to an analytic primitive's surface (0 on it)."""
    if isinstance(prim, Sphere):
        return np.abs(np.linalg.norm(p - prim.center, axis=1) - prim.radius)
    q = (p - prim.center) @ prim.rot  # local frame
    if isinstance(prim, Box):
        return np.abs((np.abs(q) - prim.half).max(1))
    return np.abs(np.maximum(np.hypot(q[:, 0], q[:, 1]) - prim.radius, np.abs(q[:, 2]) - prim.half_height))


@pytest.mark.parametrize("prim", [
    Sphere(center=[0.3, -0.2, 0.5], radius=0.4),
    Cylinder(center=[0, 0, 0.5], radius=0.3, half_height=0.5, hide_bottom=True),
    Cylinder(center=[0, 1, 0.2], radius=0.2, half_height=0.6, rot=[[0, 0, 1.0], [0, 1, 0], [-1, 0, 0]]),
    Box(center=[0, 0, 1], half=[0.5, 0.3, 1.0], hide_bottom=True),
])
def test_tessellation_is_on_the_surface_and_outward(prim):
    tol = 2e-4
    v, f = prim.tessellate(tol)
    tri = v[f]  # F,3,3
    cen = tri.mean(1)
    edge_mid = (tri[:, 0] + tri[:, 2]) / 2
    for pts in (v, cen, edge_mid):  # vertices, face centres and edge midpoints lie on the surface
        assert _surface_distance(prim, pts).max() <= tol
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    center = np.mean(prim.aabb(), axis=0)
    assert np.all(np.einsum("ij,ij->i", cen - center, nrm) > 0)  # counter-clockwise from outside
    if getattr(prim, "hide_bottom", False):  # the face resting on the ground is left out
        assert not np.any(np.all(np.abs(tri[..., 2] - prim.aabb()[0][2]) < 1e-12, axis=1))


# --------------------------------------------------------------------------- determinism


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "stage.json"}


def test_same_seed_same_bytes_and_other_seed_differs(tmp_path):
    a = _files(_render(tmp_path / "a", seed=5, views=3, size=(96, 72)))
    b = _files(_render(tmp_path / "b", seed=5, views=3, size=(96, 72)))
    c = _files(_render(tmp_path / "c", seed=6, views=3, size=(96, 72)))
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    assert {"images/0000.png", "gt/depth/0000.png.pfm", "gt/normal/0000.png.pfm", "gt/mesh.ply",
            "gt/scene.json", "sparse/cameras.bin", "sparse/images.bin", "sparse/points3D.bin"} <= a.keys()
    for k in ("images/0000.png", "gt/depth/0001.png.pfm", "gt/mesh.ply", "sparse/images.bin"):
        assert a[k] != c[k], k
    sa, sc = build_scene(5, 3, (96, 72)), build_scene(6, 3, (96, 72))
    assert not np.allclose(sa.views[0].T, sc.views[0].T)
    assert [p.name for p in sa.primitives] != [p.name for p in sc.primitives] or \
        not np.allclose(sa.primitives[-1].center, sc.primitives[-1].center)


# --------------------------------------------------------------------------- ground truth


def test_layout_and_scene_json(ws, gt):
    info, cams = gt
    assert info["seed"] == 0 and info["views"] == VIEWS and info["size"] == list(SIZE) and info["kind"] == "objects"
    assert len(cams) == VIEWS and len(list((ws / "images").glob("*.png"))) == VIEWS
    for c in cams:
        assert c["image"].shape == (SIZE[1], SIZE[0], 3) and c["depth"].shape == (SIZE[1], SIZE[0])
        assert c["normal"].shape == (SIZE[1], SIZE[0], 3)
        assert np.allclose(c["K"][:2, 2], [(SIZE[0] - 1) / 2, (SIZE[1] - 1) / 2])  # our convention
        assert (c["depth"] > 0).mean() > 0.95
    # extent: the diagonal of the bounding box of all back-projected GT depth pixels
    pts = []
    for c in cams:
        y, x = np.nonzero(c["depth"] > 0)
        pts.append(backproject(c, x, y, c["depth"][y, x].astype(np.float64)))
    pts = np.concatenate(pts)
    assert info["extent"] == pytest.approx(np.linalg.norm(pts.max(0) - pts.min(0)), rel=1e-9)
    marker = json.loads((ws / "stage.json").read_text())
    assert marker["stage"] == "synthetic" and marker["complete"] is True
    summary = marker["summary"]
    assert summary["points"] == info["sparse"]["points"] and summary["faces"] == info["mesh"]["faces"]
    assert summary["observations"] == info["sparse"]["observations"] and summary["size"] == "200x150"


def test_depth_reprojection_closes_between_views(gt):
    """p in view i -> X (GT depth) -> q in view j; where j's GT depth agrees, the GT surface
    point at q maps back onto p, and where it disagrees something nearer occludes X."""
    _, cams = gt
    scene = build_scene(0, VIEWS, SIZE, "objects")
    rng = np.random.default_rng(0)
    checked = in_front = behind = 0
    for i in range(VIEWS):
        for j in (i - 1, i + 1, i + 2, i + 4):
            if not 0 <= j < VIEWS:
                continue
            ci, cj = cams[i], cams[j]
            y = rng.integers(1, SIZE[1] - 1, 3000)
            x = rng.integers(1, SIZE[0] - 1, 3000)
            z = ci["depth"][y, x].astype(np.float64)
            _, smooth_i = bilinear(ci["depth"], np.stack([x, y], 1) - 0.5)  # p away from silhouettes in i
            ok = (z > 0) & smooth_i
            X = backproject(ci, x[ok], y[ok], z[ok])
            q, zj = project(cj, X)
            dj, smooth = bilinear(cj["depth"], q)
            _, smooth_ring = bilinear(cj["depth"], q, ring=1)
            smooth &= zj > 0
            visible = smooth & (np.abs(dj - zj) < 1e-3 * zj)
            assert visible.sum() > 0.3 * ok.sum()
            # nothing is seen *behind* a surface: disagreement means an occluder in front
            hidden = smooth_ring & (zj > 0) & ~visible
            in_front += int(np.sum(dj[hidden] < zj[hidden]))
            behind += int(np.sum(dj[hidden] >= zj[hidden]))
            # exactly so along the analytic rays: the first hit from j towards X is never beyond X
            inside = (zj > 0) & (q[:, 0] > -0.5) & (q[:, 1] > -0.5) & (q[:, 0] < SIZE[0] - 0.5) & (q[:, 1] < SIZE[1] - 0.5)
            ray = X - scene.views[j].center
            n_i = ci["normal"][y[ok], x[ok]].astype(np.float64)
            inside &= np.abs(np.einsum("ij,ij->i", ray, n_i)) > 0.05 * np.linalg.norm(ray, axis=1)  # not grazing
            hits = cast_pixels(scene, scene.views[j], q[inside, 0], q[inside, 1])
            assert np.all(hits.t <= zj[inside] * (1 + 1e-4))  # X carries float32 depth rounding
            Xb = backproject(cj, q[visible, 0], q[visible, 1], dj[visible])
            p, _ = project(ci, Xb)
            err = np.linalg.norm(p - np.stack([x[ok][visible], y[ok][visible]], 1), axis=1)
            assert np.median(err) < 0.02 and np.quantile(err, 0.99) < 0.5, (i, j, np.quantile(err, [0.5, 0.99]))
            checked += visible.sum()
    assert checked > 10000
    assert in_front > 100 and behind <= 0.01 * in_front, (in_front, behind)


def test_normals_are_unit_face_the_camera_and_match_depth(gt):
    _, cams = gt
    for c in cams:
        d, n = c["depth"], c["normal"].astype(np.float64)
        valid = d > 0
        assert np.allclose(np.linalg.norm(n[valid], axis=1), 1.0, atol=1e-5)
        assert np.all(n[~valid] == 0)
        H, W = d.shape
        yy, xx = np.mgrid[0:H, 0:W]
        X = backproject(c, xx.ravel(), yy.ravel(), d.ravel().astype(np.float64)).reshape(H, W, 3)
        center = -c["T"][:3, :3].T @ c["T"][:3, 3]
        assert np.all(np.einsum("ijk,ijk->ij", n, X - center)[valid] < 0)  # facing the camera
        # depth-derived normals where the 3x3 neighbourhood is one plane (same GT normal, no depth step)
        dx = X[1:-1, 2:] - X[1:-1, :-2]
        dy = X[2:, 1:-1] - X[:-2, 1:-1]
        nd = np.cross(dy, dx)
        nd /= np.linalg.norm(nd, axis=2, keepdims=True) + 1e-30
        nc = n[1:-1, 1:-1]
        planar = valid[1:-1, 1:-1].copy()
        for sy in (0, 1, 2):
            for sx in (0, 1, 2):
                nb = n[sy:H - 2 + sy, sx:W - 2 + sx]
                planar &= np.einsum("ijk,ijk->ij", nb, nc) > 1 - 1e-9
                nd_ = d[sy:H - 2 + sy, sx:W - 2 + sx]
                planar &= (nd_ > 0) & (np.abs(nd_ - d[1:-1, 1:-1]) < 0.02 * d[1:-1, 1:-1])  # one surface
        assert planar.mean() > 0.5
        cos = np.abs(np.einsum("ijk,ijk->ij", nd, nc))[planar]
        assert np.degrees(np.arccos(np.clip(cos.min(), -1, 1))) < 0.5


def test_mesh_holds_the_depth_surfaces(ws, gt):
    info, cams = gt
    mesh = read_ply(ws / "gt" / "mesh.ply")
    verts = np.asarray(mesh["xyz"] if "xyz" in mesh else np.stack([mesh["x"], mesh["y"], mesh["z"]], 1), np.float64)
    faces = np.asarray(mesh["faces"] if "faces" in mesh else mesh["vertex_indices"])
    assert len(faces) == info["mesh"]["faces"] and len(verts) == info["mesh"]["vertices"]
    rng = np.random.default_rng(1)
    pts = []
    for c in cams:
        y, x = np.nonzero(c["depth"] > 0)
        k = rng.choice(len(x), 800, replace=False)
        pts.append(backproject(c, x[k], y[k], c["depth"][y[k], x[k]].astype(np.float64)))
    pts = np.concatenate(pts)
    try:
        from mvsrecon.utils.lazy import import_open3d
        o3d = import_open3d()
    except Exception as e:  # noqa: BLE001
        pytest.skip(f"open3d unavailable: {e}")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    dist = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    # float32 depth (relative 6e-8) and float32 mesh vertices (PLY) bound this from below
    assert dist.max() < 1e-4 * info["extent"], dist.max() / info["extent"]
    assert info["mesh"]["tolerance"] < 1e-4 * info["extent"]


def test_sparse_model_loads_and_points_are_truly_visible(ws, gt):
    pycolmap = pytest.importorskip("pycolmap")
    info, cams = gt
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    assert rec.num_images() == VIEWS and rec.num_points3D() == info["sparse"]["points"] > 500
    cam = rec.camera(1)
    assert cam.model_name == "PINHOLE"
    fx, fy, cx, cy = cam.params
    K = cams[0]["K"]
    assert np.allclose([fx, fy, cx, cy], [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])
    by_name = {c["name"]: c for c in cams}
    rel = []
    for image in rec.images.values():
        c = by_name[image.name]
        assert np.allclose(image.cam_from_world().matrix(), c["T"][:3], atol=1e-9)
        obs = [p for p in image.points2D if p.has_point3D()]
        assert len(obs) > 100
        xyz = np.array([rec.point3D(p.point3D_id).xyz for p in obs])
        xy = np.array([p.xy for p in obs]) - 0.5  # COLMAP -> our convention
        q, z = project(c, xyz)
        assert np.abs(q - xy).max() < 1e-6
        xi, yi = np.rint(xy[:, 0]).astype(int), np.rint(xy[:, 1]).astype(int)
        rel.append(np.abs(c["depth"][yi, xi] - z) / z)
    rel = np.concatenate(rel)
    assert np.median(rel) < 2e-3 and np.mean(rel < 0.02) > 0.97
    assert min(len(p.track.elements) for p in rec.points3D.values()) >= 2


def test_workspace_is_accepted_as_it_is(ws, gt):
    importer = pytest.importorskip("mvsrecon.scene.importer")
    info, cams = gt
    scene = importer.import_workspace(ws)
    assert [v.name for v in scene.views] == [c["name"] for c in cams]
    for v, c in zip(scene.views, cams):
        assert np.allclose(v.K, c["K"], atol=1e-9) and np.allclose(v.T, c["T"], atol=1e-9)
    assert len(scene.points) == info["sparse"]["points"]


def test_texture_is_photo_consistent_and_rich(gt):
    """Colours agree across views at true correspondences (and not at wrong ones), and the
    images have texture everywhere a 7x7 NCC window would look."""
    _, cams = gt
    ci, cj = cams[2], cams[3]
    H, W = ci["depth"].shape
    yy, xx = np.mgrid[8:H - 8:2, 8:W - 8:2]
    x, y = xx.ravel(), yy.ravel()
    z = ci["depth"][y, x].astype(np.float64)
    X = backproject(ci, x, y, z)
    q, zj = project(cj, X)
    dj, smooth = bilinear(cj["depth"], q)
    vis = smooth & (np.abs(dj - zj) < 1e-3 * zj)
    qi = np.rint(q[vis]).astype(int)
    ok = (qi[:, 0] >= 3) & (qi[:, 1] >= 3) & (qi[:, 0] < W - 3) & (qi[:, 1] < H - 3)
    pi = np.stack([x[vis][ok], y[vis][ok]], 1)
    qi = qi[ok]
    gi = ci["image"].astype(np.float64).mean(2)
    gj = cj["image"].astype(np.float64).mean(2)

    def patches(g, p):
        o = np.arange(-3, 4)
        return g[p[:, 1, None, None] + o[None, :, None], p[:, 0, None, None] + o[None, None, :]].reshape(len(p), -1)

    a, b = patches(gi, pi), patches(gj, qi)
    b_wrong = patches(gj, np.clip(qi + [5, 3], 3, [W - 4, H - 4]))

    def ncc(u, v):
        u = u - u.mean(1, keepdims=True)
        v = v - v.mean(1, keepdims=True)
        return (u * v).sum(1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1) + 1e-9)

    assert len(a) > 1000
    assert np.median(ncc(a, b)) > 0.8 and np.median(ncc(a, b_wrong)) < 0.3
    assert np.median(np.abs(a - b)) < 12  # grey levels
    assert np.mean(a.std(1) > 4) > 0.9  # texture in nearly every 7x7 window


def test_sift_locks_on_and_matches_are_geometrically_right(gt):
    cv2 = pytest.importorskip("cv2")
    _, cams = gt
    ci, cj = cams[1], cams[2]
    sift = cv2.SIFT_create()
    ki, di = sift.detectAndCompute(cv2.cvtColor(ci["image"], cv2.COLOR_RGB2GRAY), None)
    kj, dj = sift.detectAndCompute(cv2.cvtColor(cj["image"], cv2.COLOR_RGB2GRAY), None)
    assert len(ki) > 150 and len(kj) > 150
    matches = [m for m, n in cv2.BFMatcher().knnMatch(di, dj, k=2) if m.distance < 0.8 * n.distance]
    assert len(matches) > 40
    p = np.array([ki[m.queryIdx].pt for m in matches])
    q = np.array([kj[m.trainIdx].pt for m in matches])
    xi, yi = np.rint(p[:, 0]).astype(int), np.rint(p[:, 1]).astype(int)
    z = ci["depth"][yi, xi].astype(np.float64)
    ok = z > 0
    X = backproject(ci, p[ok, 0], p[ok, 1], z[ok])
    q_true, _ = project(cj, X)
    err = np.linalg.norm(q_true - q[ok], axis=1)
    # (at 200x150 the objects scene gives ~60 matches, ~65 % within 2 px; 320x240 ~110, ~75 %)
    assert np.sum(err < 2.0) > 30 and np.mean(err < 2.0) > 0.5, np.quantile(err, [0.25, 0.5, 0.75])


@pytest.mark.parametrize("kind", ["room", "facade", "street", "relief"])
def test_other_kinds_render(kind):
    scene = build_scene(1, 3, (80, 60), kind)
    for v in scene.views:
        rgb, depth, normal = render_view(scene, v)
        assert rgb.shape == (60, 80, 3) and rgb.std() > 10
        # a closed room has no sky; the relief wall is as wide and tall as the views need
        assert (depth > 0).mean() > (0.6 if kind in ("facade", "street") else 0.999)
        assert np.allclose(np.linalg.norm(normal[depth > 0], axis=1), 1, atol=1e-5)
        assert depth[depth > 0].min() > 0.3  # the camera is not inside or against an object


def test_street_grows_with_views_and_photos_overlap_only_neighbours(tmp_path):
    from mvsrecon.synthetic.scene import STREET_STEP
    from mvsrecon.synthetic.sparse import visible_in

    short, long = build_scene(0, 10, (80, 60), "street"), build_scene(0, 60, (80, 60), "street")
    walk = lambda sc: np.linalg.norm(sc.views[-1].center - sc.views[0].center)  # noqa: E731
    assert walk(short) == pytest.approx(9 * STREET_STEP, abs=0.2) and walk(long) == pytest.approx(59 * STREET_STEP, abs=0.2)
    assert long.aabb()[1][0] - long.aabb()[0][0] > walk(long) + 10  # buildings beyond both ends of the walk
    first = long.views[0]
    xs, ys = (g.ravel() for g in np.meshgrid(np.arange(0, 80, 4.0), np.arange(0, 60, 4.0)))
    hits = cast_pixels(long, first, xs, ys)
    pts = first.center + hits.t[:, None] * ray_dirs(first, xs, ys)  # the surfaces photo 0 sees
    ok = np.isfinite(hits.t)
    seen = [visible_in(long, v, pts[ok], hits.normal[ok])[0].mean() for v in long.views]
    assert seen[1] > 0.7 and seen[3] > 0.4  # the next photos see most of the first one's surfaces
    assert max(seen[20:]) == 0.0  # photos 20 m down the street see none of them
    s = run_synthetic(SyntheticConfig(views=4, width=64, height=48, kind="street"), tmp_path / "street")
    assert s.views == 4 and s.points > 100 and s.faces > 100


RELIEF_SIZE = (240, 180)


@pytest.fixture(scope="module")
def relief(tmp_path_factory):
    """The relief scene (seed 0, 4 views) as the stage writes it, and its description."""
    ws = _render(tmp_path_factory.mktemp("relief") / "scene", seed=0, views=4, size=RELIEF_SIZE, kind="relief")
    return build_scene(0, 4, RELIEF_SIZE, "relief"), *_load_gt(ws)


def _depth_steps(cam, recess: float = 0.0) -> np.ndarray:
    """(H,W) bool: pixels at a depth discontinuity, i.e. a 4-neighbour whose GT surface point
    lies more than 0.2 m off this pixel's tangent plane or this one off the neighbour's (a
    slanted plane such as the street has none); with ``recess`` > 0, only those where one of the
    two points lies more than ``recess`` behind the wall plane y = 0 (a step into a hole)."""
    d, n = cam["depth"].astype(np.float64), cam["normal"].astype(np.float64)
    H, W = d.shape
    yy, xx = np.mgrid[0:H, 0:W]
    X = backproject(cam, xx.ravel(), yy.ravel(), d.ravel()).reshape(H, W, 3)
    out = np.zeros((H, W), bool)
    for a, b in (((slice(None), slice(0, -1)), (slice(None), slice(1, None))),
                 ((slice(0, -1), slice(None)), (slice(1, None), slice(None)))):
        D = X[b] - X[a]
        step = np.maximum(np.abs(np.einsum("ijk,ijk->ij", n[a], D)), np.abs(np.einsum("ijk,ijk->ij", n[b], D))) > 0.2
        if recess > 0:
            step &= np.maximum(X[a][..., 1], X[b][..., 1]) > recess
        out[a] |= step
        out[b] |= step
    return out


def test_relief_has_many_more_depth_steps_than_facade(relief):
    """Every relief view is seen whole (no sky, no wall end) and has depth discontinuities at
    far more pixels than the facade's views (seed 0, 4 views, 240x180: measured 0.120-0.123 of
    the pixels against 0.061-0.064), a good part of them steps into the window recesses (0.045-
    0.050), which the facade, all of it in front of its wall plane, has none of."""
    scene, _, cams = relief
    facade = build_scene(0, 4, RELIEF_SIZE, "facade")
    fac = []
    for v in facade.views:
        _, depth, normal = render_view(facade, v)
        c = {"K": v.K, "T": v.T, "depth": depth, "normal": normal}
        fac.append((_depth_steps(c).mean(), _depth_steps(c, recess=0.2).mean()))
    fac = np.array(fac)
    rel = np.array([(_depth_steps(c).mean(), _depth_steps(c, recess=0.2).mean()) for c in cams])
    assert all((c["depth"] > 0).all() for c in cams)
    assert rel[:, 0].min() > 1.6 * fac[:, 0].max() and rel[:, 0].min() > 0.09, (rel, fac)
    assert rel[:, 1].min() > 0.03 and fac[:, 1].max() == 0.0, (rel, fac)


def test_relief_glass_lies_at_the_back_of_real_openings(relief):
    """The wall is pieces around the openings (their areas add up to the wall's less the
    openings', none covers an opening), each opening recessed RELIEF_RECESS with its reveals,
    and the GT depth at the windows' pane centres lies beyond the wall plane by the recess depth
    (along the ray: wall-plane depth + recess / ray y component)."""
    from mvsrecon.synthetic.scene import RELIEF_RECESS

    scene, _, cams = relief
    by_name = {p.name: p for p in scene.primitives}
    glass = {p.name[len("glass"):]: p for p in scene.primitives if p.name.startswith("glass")}
    backs = [p for p in scene.primitives if p.name.startswith(("glass", "door"))]
    walls = [p for p in scene.primitives if p.name.startswith("wall")]
    assert len(glass) >= 8 and all(isinstance(p, Quad) for p in walls + backs)
    lo, hi = np.min([p.aabb()[0] for p in walls], 0), np.max([p.aabb()[1] for p in walls], 0)
    area = lambda p: 4 * p.half[0] * p.half[1]  # noqa: E731
    assert sum(map(area, walls)) + sum(map(area, backs)) == pytest.approx((hi[0] - lo[0]) * (hi[2] - lo[2]), rel=1e-9)
    for g in backs:
        d = g.center[1]
        assert RELIEF_RECESS[0] <= d <= RELIEF_RECESS[1]
        assert not any(np.all(np.abs((g.center - w.center)[[0, 2]]) < w.half) for w in walls)
        tag = g.name[len("glass"):] if g.name.startswith("glass") else "door"
        for side in "lrtb":
            r = by_name[f"reveal_{side}{tag}"]
            assert r.center[1] == pytest.approx(d / 2) and max(r.half) >= d / 2 - 1e-12
    checked = 0
    for v, c in zip(scene.views, cams):
        for tag, g in glass.items():
            if f"balcony{tag}" in by_name:  # its railing may stand in front
                continue
            side = -np.sign(v.center[0] - g.center[0])  # the pane away from the camera: no reveal in front
            P = g.center + [side * g.half[0] / 2, 0, 0]
            q, _ = project(c, P[None])
            x, y = np.rint(q[0]).astype(int)
            if not (1 <= x < RELIEF_SIZE[0] - 1 and 1 <= y < RELIEF_SIZE[1] - 1):
                continue
            r = ray_dirs(v, np.array([float(x)]), np.array([float(y)]))[0]
            wall_depth = -v.center[1] / r[1]  # where the ray meets the wall plane y = 0
            gap = float(c["depth"][y, x]) - wall_depth
            assert gap * r[1] == pytest.approx(g.center[1], abs=1e-3), (v.name, tag)
            assert gap > g.center[1] - 0.05
            checked += 1
    assert checked >= 12


def test_relief_wall_points_reproject_between_views(relief):
    """Points of the wall face (GT back-projected, on the plane y = 0) seen by view 0 land,
    through view 1's or 3's GT depth, back on their pixel; where the other view's depth
    disagrees something nearer hides them there (a balcony, a pilaster, a sill), never
    something behind."""
    scene, _, cams = relief
    W, H = RELIEF_SIZE
    ci = cams[0]
    yy, xx = np.mgrid[1:H - 1, 1:W - 1]
    x, y = xx.ravel(), yy.ravel()
    z = ci["depth"][y, x].astype(np.float64)
    X = backproject(ci, x, y, z)
    _, smooth_i = bilinear(ci["depth"], np.stack([x, y], 1) - 0.5)
    wall = smooth_i & (np.abs(X[:, 1]) < 1e-4 * z) & (ci["normal"][y, x, 1] < -0.999)
    assert wall.mean() > 0.3
    for j in (1, 3):
        cj = cams[j]
        q, zj = project(cj, X[wall])
        dj, smooth = bilinear(cj["depth"], q)
        _, smooth_ring = bilinear(cj["depth"], q, ring=1)
        visible = smooth & (np.abs(dj - zj) < 1e-3 * zj)
        assert visible.mean() > 0.8, visible.mean()  # measured 0.86 (view 3) and 0.92 (view 1)
        hidden = smooth_ring & ~visible  # away from depth edges (where bilinear depth mixes surfaces)
        assert np.all(dj[hidden] < zj[hidden])
        Xb = backproject(cj, q[visible, 0], q[visible, 1], dj[visible])
        p, _ = project(ci, Xb)
        err = np.linalg.norm(p - np.stack([x[wall][visible], y[wall][visible]], 1), axis=1)
        assert np.median(err) < 0.02 and np.quantile(err, 0.99) < 0.5, np.quantile(err, [0.5, 0.99])
        # along the analytic rays of view j: the first hit is never beyond the wall point, and
        # railings, pilasters, canopies hide hundreds of them (measured 352 and 485)
        inside = (q[:, 0] > 0) & (q[:, 1] > 0) & (q[:, 0] < W - 1) & (q[:, 1] < H - 1)
        hits = cast_pixels(scene, scene.views[j], q[inside, 0], q[inside, 1])
        assert np.all(hits.t <= zj[inside] * (1 + 1e-4))
        assert np.sum(hits.t < zj[inside] * (1 - 1e-3)) > 150


# --------------------------------------------------------------------------- stage behaviour


def test_stage_skips_refuses_and_overwrites(tmp_path):
    out, conf, events = tmp_path / "s", SyntheticConfig(seed=1, views=2, width=48, height=32), []
    first = run_synthetic(conf, out, progress=events.append)
    assert [e.kind for e in events] == ["start", "item", "item", "end"] and events[-1].info["summary"] == first
    marker = (out / "stage.json").read_text()
    assert json.loads(marker)["summary"] == dataclasses.asdict(first)
    assert run_synthetic(conf, out, progress=events.append) == first  # same config: skipped, same summary
    assert (out / "stage.json").read_text() == marker and (events[-1].kind, events[-1].status) == ("end", "skipped")
    with pytest.raises(StageConfigError, match="views"):
        _render(out, seed=1, views=3)
    _render(out, seed=1, views=3, overwrite=True)
    assert len(list((out / "images").glob("*.png"))) == 3
    _render(out, seed=1, views=2, overwrite=True)
    assert sorted(p.name for p in (out / "images").iterdir()) == ["0000.png", "0001.png"]  # no stale views
    assert sorted(p.name for p in (out / "gt" / "depth").iterdir()) == ["0000.png.pfm", "0001.png.pfm"]
    other = tmp_path / "photos"
    other.mkdir()
    (other / "mine.jpg").write_bytes(b"x")
    with pytest.raises(WorkspaceError):
        _render(other, views=2)
    assert (other / "mine.jpg").exists()
    with pytest.raises(InputError, match="moon"):
        _render(tmp_path / "k", kind="moon")
    with pytest.raises(InputError, match="at least 2 views"):
        _render(tmp_path / "k", views=1)


def _exit_code(argv) -> int:
    from cli.main import main

    try:
        main(argv)
    except SystemExit as e:
        return int(e.code or 0)
    return 0


def test_cli_synthetic(tmp_path, capsys):
    args = ["synthetic", str(tmp_path / "c"), "--seed", "2", "--views", "2", "--size", "64x48"]
    assert _exit_code(args) == 0
    assert len(list((tmp_path / "c" / "images").glob("*.png"))) == 2
    assert json.loads((tmp_path / "c" / "gt" / "scene.json").read_text())["size"] == [64, 48]
    out = capsys.readouterr().out
    assert "synthetic scene" in out and "2 x 64x48" in out and "triangles" in out
    assert _exit_code(args) == 0 and "up to date" in capsys.readouterr().out
    assert _exit_code(args[:3] + ["3"] + args[4:]) == 2
    err = capsys.readouterr().err
    assert "--seed" in err and "pass --overwrite" in err  # the changed option and the fix
    assert _exit_code(["synthetic", str(tmp_path / "d"), "--size", "64by48"]) == 2
    assert "WIDTHxHEIGHT" in capsys.readouterr().err
