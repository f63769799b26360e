"""What a folder holds for the viewer: cameras, SfM points, the fused cloud, a mesh, depth maps.

Reads only what the stages write (no viser here, so it is tested without a browser):

* a run folder (``mvsrecon run IMAGES OUT``): its depth workspace ``OUT/dense`` when the depth stage
  started, else its SfM model; the cloud ``OUT/fusion/fused.ply`` (the fusion stage's own output;
  ``OUT/fused.ply`` is a copy written after it) or ``OUT/fused.ply``; ``mesh.ply`` beside the cloud;
* a depth workspace (``scene.json``, ``depth/``): its cameras (at the depth maps' size), its sparse
  points, the maps, ``fusion/fused.ply``;
* a COLMAP sparse model folder (``cameras``, ``images``, ``points3D``), or a folder whose ``sparse/``
  holds one (a COLMAP workspace, the bundled sample): its cameras and points, with the photos from
  the ``images/`` folder beside it;
* a PLY: that cloud (or mesh, when it has faces), with the cameras of the run or workspace it is in.

Everything is found leniently: a folder that is half-way through a run shows what exists so far.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mvsrecon.errors import InputError, MvsreconError
from mvsrecon.stage import read_marker

FIX = ("pass a run folder (mvsrecon run IMAGES OUT), a depth workspace (with scene.json), "
       "a .ply cloud or mesh, or a COLMAP sparse model folder")


@dataclass
class Camera:
    """One posed photo: ``K`` (3,3) with the top-left pixel centre at (0,0), ``T`` (4,4) world-to-camera,
    both for an image of ``width`` x ``height``; ``image`` the photo on disk, if found."""

    name: str
    width: int
    height: int
    K: np.ndarray
    T: np.ndarray
    image: Path | None = None

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in the world."""
        return -self.T[:3, :3].T @ self.T[:3, 3]

    @property
    def fov(self) -> float:
        """Vertical field of view in radians."""
        return float(2 * np.arctan2(self.height / 2, self.K[1, 1]))


@dataclass
class Content:
    """What :func:`find_content` found; any part may be missing (None or empty)."""

    path: Path
    kind: str
    """run, depth workspace, colmap model, cloud or mesh."""
    cameras: list[Camera] = field(default_factory=list)
    sparse_xyz: np.ndarray | None = None
    """(P,3) SfM points."""
    sparse_rgb: np.ndarray | None = None
    cloud: Path | None = None
    mesh: Path | None = None
    depth_root: Path | None = None
    """The depth workspace whose ``preview/``, ``depth/`` and ``confidence/`` hold the cameras' maps;
    the cameras are then in its ``scene.json`` order (the order of a ``.vis`` file's view indices)."""


@dataclass
class Cloud:
    """A point cloud as the viewer sends it: at most the budget, every ``stride``-th point of ``total``."""

    xyz: np.ndarray
    """(N,3) float32."""
    rgb: np.ndarray
    """(N,3) uint8."""
    confidence: np.ndarray | None
    """(N,) float32 when the PLY carries it (fused clouds do)."""
    total: int
    stride: int
    path: Path
    per_view: np.ndarray | None = None
    """(V,) fused points whose visibility list (the ``.vis`` beside the PLY) names each view, for
    views in the depth workspace's order; None without a readable ``.vis`` and ``num_views``."""

    @property
    def kept(self) -> str:
        """What the viewer shows of the cloud, in words."""
        if self.stride == 1:
            return f"all {self.total:,} points"
        return f"{len(self.xyz):,} of {self.total:,} points (every {self.stride}th, --max-points)"


# ----------------------------------------------------------------------------- finding


def _is_run(folder: Path) -> bool:
    return (read_marker(folder) or {}).get("stage") == "sfm"


def _is_depth_workspace(folder: Path) -> bool:
    return (folder / "scene.json").is_file()


def _model_dir(folder: Path) -> Path | None:
    """The COLMAP model in ``folder``, ``folder/sparse`` or ``folder/sparse/0``, if any."""
    from mvsrecon.io.colmap_model import model_format

    for d in (folder, folder / "sparse", folder / "sparse" / "0"):
        if d.is_dir() and model_format(d):
            return d
    return None


def find_content(path: str | Path, *, strict: bool = True) -> Content:
    """What ``path`` holds for the viewer (see the module doc). ``strict``: an InputError when it
    holds nothing to show (a live viewer passes False: the folder fills while it looks)."""
    path = Path(path)
    if not path.exists():
        if strict:
            raise InputError("nothing to view: the path does not exist", path, FIX)
        return Content(path, "empty")
    if path.is_file():
        content = _file_content(path)
    elif _is_run(path):
        content = _run_content(path)
    elif _is_depth_workspace(path):
        content = _workspace_content(path, path)
    elif _model_dir(path) is not None:
        content = _model_content(path, _model_dir(path))
    else:
        content = Content(path, "empty")
    if strict and not (content.cameras or content.cloud or content.mesh or content.sparse_xyz is not None):
        raise InputError("nothing to view here: no cameras, cloud or mesh", path, FIX)
    return content


def _file_content(path: Path) -> Content:
    if path.suffix.lower() != ".ply":
        raise InputError("the viewer opens .ply files and folders, not this file", path, FIX)
    from mvsrecon.io.ply import _parse_header

    with open(path, "rb") as f:
        elements = _parse_header(f.read(1 << 16), path)[1]  # the header only
    is_mesh = any(e.name == "face" and e.count > 0 for e in elements)
    content = Content(path, "mesh" if is_mesh else "cloud")
    # the cameras of the run or depth workspace the file is in (OUT/fused.ply, OUT/fusion/fused.ply)
    for folder in (path.parent, path.parent.parent):
        if _is_run(folder):
            around = _run_content(folder)
        elif _is_depth_workspace(folder):
            around = _workspace_content(folder, folder)
        else:
            continue
        content.cameras, content.depth_root = around.cameras, around.depth_root
        content.sparse_xyz, content.sparse_rgb = around.sparse_xyz, around.sparse_rgb
        break
    if is_mesh:
        content.mesh = path
    else:
        content.cloud = path
        mesh = path.with_name("mesh.ply")
        content.mesh = mesh if mesh.is_file() else None
    return content


def _cloud_in(folder: Path) -> Path | None:
    for p in (folder / "fusion" / "fused.ply", folder / "fused.ply"):
        if p.is_file():
            return p
    return None


def _run_content(out: Path) -> Content:
    dense = out / "dense"
    if _is_depth_workspace(dense):
        content = _workspace_content(out, dense)
    else:
        model = _model_dir(dense) or _model_dir(out)
        content = _model_content(out, model) if model is not None else Content(out, "run")
        if model is not None and model.parent == out:  # distorted SfM model: photos where the run read them
            folder = (read_marker(out) or {}).get("inputs", {}).get("images")
            for cam in content.cameras:
                photo = Path(folder) / cam.name if folder else None
                cam.image = photo if photo is not None and photo.is_file() else None
    content.kind = "run"
    content.cloud = _cloud_in(out)
    content.mesh = next((p for p in (out / "mesh.ply", out / "fusion" / "mesh.ply") if p.is_file()), None)
    return content


def _workspace_content(path: Path, root: Path) -> Content:
    from mvsrecon.depth.workspace import image_file
    from mvsrecon.scene.io import load_scene_json

    try:
        scene = load_scene_json(root / "scene.json")
    except MvsreconError:
        return Content(path, "depth workspace")
    cameras = []
    for v in scene.views:
        image = image_file(v, root)
        cameras.append(Camera(v.name, v.width, v.height, v.K.copy(), v.T.copy(), image if image.is_file() else None))
    content = Content(path, "depth workspace", cameras, depth_root=root, cloud=_cloud_in(root))
    if scene.points is not None and len(scene.points):
        content.sparse_xyz = np.asarray(scene.points, np.float32)
        content.sparse_rgb = (np.asarray(scene.point_colors, np.uint8) if scene.point_colors is not None
                              else np.full((len(scene.points), 3), 160, np.uint8))
    if content.cloud is not None and content.cloud.with_name("mesh.ply").is_file():
        content.mesh = content.cloud.with_name("mesh.ply")
    return content


def _model_content(path: Path, model: Path) -> Content:
    """Cameras and points of a COLMAP model; photos from the ``images/`` folder beside it."""
    from mvsrecon.io.colmap_model import read_colmap_model

    rec = read_colmap_model(model)
    image_dir = next((d / "images" for d in (model.parent, model.parent.parent, path) if (d / "images").is_dir()), None)
    cameras = []
    for im in sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name):
        cam = rec.camera(im.camera_id)
        K = np.asarray(cam.calibration_matrix(), np.float64).copy()  # pinhole part of any model: for a frustum
        K[:2, 2] -= 0.5
        T = np.eye(4)
        T[:3, :4] = im.cam_from_world().matrix()
        photo = image_dir / im.name if image_dir is not None else None
        cameras.append(Camera(im.name, int(cam.width), int(cam.height), K, T,
                              photo if photo is not None and photo.is_file() else None))
    content = Content(path, "colmap model", cameras)
    if rec.points3D:
        ids = sorted(rec.points3D)
        content.sparse_xyz = np.array([rec.points3D[i].xyz for i in ids], np.float32)
        content.sparse_rgb = np.array([rec.points3D[i].color for i in ids], np.uint8)
    return content


# ----------------------------------------------------------------------------- reading


def read_cloud(path: str | Path, max_points: int, views: int | None = None) -> Cloud:
    """The cloud at ``path`` with at most ``max_points`` points, every k-th one (the fusion writes a
    reference view's points together, so a stride keeps every part of the surface); with ``views``
    (the depth workspace's view count) also the fused points per view from the ``.vis`` beside it."""
    from mvsrecon.io.ply import read_ply

    path = Path(path)
    ply = read_ply(path)
    xyz = ply["xyz"]
    total = len(xyz)
    stride = max(1, -(-total // max_points))
    rgb = ply.get("rgb")
    if rgb is None:
        rgb = np.full((total, 3), 200, np.uint8)
    confidence = ply.get("confidence")
    per_view = None
    if views is not None and "num_views" in ply:
        per_view = _points_per_view(path, np.asarray(ply["num_views"], np.int64), views)
    return Cloud(np.ascontiguousarray(xyz[::stride], np.float32), np.ascontiguousarray(rgb[::stride]),
                 None if confidence is None else np.ascontiguousarray(confidence[::stride], np.float32),
                 total, stride, path, per_view)


def _points_per_view(ply: Path, counts: np.ndarray, views: int) -> np.ndarray | None:
    """(views,) how many points list each view in the ``.vis`` beside ``ply``, whose per-point
    counts the PLY's ``num_views`` gives (so the index words are found without walking the file)."""
    from mvsrecon.io.vis import vis_path

    try:
        data = vis_path(ply).read_bytes()
    except OSError:
        return None
    words = np.frombuffer(data, dtype="<u4", offset=8) if len(data) >= 8 else np.zeros(0, "<u4")
    if len(data) < 8 or int.from_bytes(data[:8], "little") != counts.size or words.size != counts.size + counts.sum():
        return None  # a .vis of another cloud
    starts = np.arange(counts.size) + np.concatenate([[0], np.cumsum(counts)[:-1]])
    is_index = np.ones(words.size, bool)
    is_index[starts] = False
    indices = words[is_index].astype(np.int64)
    return np.bincount(indices[indices < views], minlength=views)[:views]


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(V,3) float32 vertices, (F,3) int32 faces and (V,3) uint8 colours (or None) of a PLY mesh."""
    from mvsrecon.io.ply import read_ply

    ply = read_ply(path)
    if "faces" not in ply:
        raise InputError("this PLY has no faces, so it is not a mesh", path, "pass the mesh `mvsrecon mesh` wrote")
    return ply["xyz"].astype(np.float32), ply["faces"].astype(np.int32), ply.get("rgb")


def thumbnail(path: str | Path | None, size: int) -> np.ndarray | None:
    """(h,w,3) uint8 of the image at ``path`` with its longer side at most ``size``, or None."""
    if path is None:
        return None
    from PIL import Image

    try:
        with Image.open(path) as im:
            im.draft("RGB", (size, size))  # JPEG: decode at a reduced scale
            im = im.convert("RGB")
            im.thumbnail((size, size))
            return np.asarray(im)
    except (OSError, ValueError):
        return None


def view_map(root: Path | None, name: str, which: str, size: int) -> np.ndarray | None:
    """The depth stage's preview of view ``name`` (``which``: depth or confidence) at most ``size``
    pixels wide, or None when the view has no map yet."""
    if root is None:
        return None
    from mvsrecon.depth.workspace import view_paths

    preview = view_paths(root, name)["preview_depth" if which == "depth" else "preview_confidence"]
    return thumbnail(preview if preview.is_file() else None, size)


def has_depth(root: Path | None, name: str) -> bool:
    """True when view ``name`` of the depth workspace ``root`` has its finished record."""
    from mvsrecon.depth.workspace import record_path

    return root is not None and record_path(root, name).is_file()


def looked_at(cameras: list[Camera]) -> np.ndarray | None:
    """The point nearest to every camera's optical axis (least squares), or None when the axes are
    close to parallel (a camera moving forward, a single camera)."""
    if len(cameras) < 2:
        return None
    A, b = np.zeros((3, 3)), np.zeros(3)
    for c in cameras:
        d = c.T[2, :3]  # the optical axis in the world: the third row of the world-to-camera rotation
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c.center
    if np.linalg.cond(A) > 1e4:
        return None
    return np.linalg.solve(A, b)


def home_view(cameras: list[Camera], points: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the viewer's camera starts: (position, look_at, up). It looks at what the cameras look
    at (else the median of ``points``, else the cameras' centre) from the side of the first camera,
    raised towards the cameras' mean position and pulled back, with the cameras' mean up direction
    (their -y axis) as up; with no cameras, along +z with -y up."""
    centres = np.array([c.center for c in cameras]).reshape(-1, 3)
    has_points = points is not None and len(points)
    look_at = looked_at(cameras)
    if look_at is None and has_points:
        look_at = np.median(np.asarray(points, np.float64)[:: max(1, len(points) // 100_000)], axis=0)
    elif look_at is None:
        look_at = centres.mean(0) if len(centres) else np.zeros(3)
    if not len(centres):
        extent = float(np.ptp(points, axis=0).max()) if has_points else 1.0
        return look_at + np.array([0.0, 0.0, -1.2 * extent]), look_at, np.array([0.0, -1.0, 0.0])
    up = np.mean([-c.T[1, :3] for c in cameras], axis=0)  # -y of each camera in the world
    up = up / np.linalg.norm(up) if np.linalg.norm(up) > 1e-9 else np.array([0.0, -1.0, 0.0])
    radius = float(np.median(np.linalg.norm(centres - look_at, axis=1))) or 1.0
    side = (centres[0] - look_at) + (centres.mean(0) - look_at)
    side = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-9 else -cameras[0].T[2, :3]
    return look_at + side * 1.5 * radius + up * radius, look_at, up
