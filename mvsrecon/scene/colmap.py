"""Our :class:`~mvsrecon.scene.model.Scene` from and to a COLMAP sparse model (pycolmap.Reconstruction).

Views sorted by image **name** (COLMAP
image ids follow the database, not the names), only registered images, only undistorted
pinhole cameras (PINHOLE, SIMPLE_PINHOLE), ``K`` with the principal point shifted by -0.5
(COLMAP puts the top-left pixel centre at (0.5, 0.5), we put it at (0, 0)).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import WorkspaceError
from ..io.colmap_model import PINHOLE_MODELS, write_reconstruction
from ..utils.lazy import import_pycolmap
from .model import Scene, View


def _pose_matrix(image) -> np.ndarray:
    T = np.eye(4)
    T[:3, :4] = image.cam_from_world().matrix()
    return T


def colmap_camera_to_K(camera) -> np.ndarray:
    """(3,3) K in our convention (top-left pixel centre at 0) of a pinhole pycolmap camera."""
    K = np.asarray(camera.calibration_matrix(), dtype=np.float64).copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def scene_from_reconstruction(rec, image_dir: str | Path, *, check_images: bool = True) -> Scene:
    """Our Scene from a pycolmap.Reconstruction of undistorted (pinhole) images.

    Views are the registered images sorted by name, with ``image_path = image_dir / name``,
    size and K from their camera, T = cam_from_world, ``camera_id`` set. ``Scene.points`` are
    the 3D points in increasing point3D id order, ``View.point_ids`` the sorted indices of the
    points each view observes. With ``check_images`` every image must exist with the camera's
    size (its header is read, not its pixels).
    """
    image_dir = Path(image_dir)
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if not images:
        raise WorkspaceError("the COLMAP model has no registered image", image_dir,
                             "structure from motion failed on these photos; re-run it")
    for im in images:
        camera = rec.camera(im.camera_id)
        if camera.model.name not in PINHOLE_MODELS:
            raise WorkspaceError(
                f"image {im.name!r} uses a {camera.model.name} camera (camera {im.camera_id}); "
                "depth estimation needs undistorted pinhole images", image_dir,
                "undistort first (COLMAP image_undistorter or pycolmap.undistort_images) and "
                "load the undistorted model and images")

    point_ids = sorted(rec.points3D)
    index_of = {pid: i for i, pid in enumerate(point_ids)}
    points = np.array([rec.points3D[pid].xyz for pid in point_ids], dtype=np.float64).reshape(-1, 3)
    colors = np.array([rec.points3D[pid].color for pid in point_ids], dtype=np.uint8).reshape(-1, 3)
    observed: dict[int, set[int]] = {im.image_id: set() for im in images}
    for pid in point_ids:
        for el in rec.points3D[pid].track.elements:
            if el.image_id in observed:
                observed[el.image_id].add(index_of[pid])

    views = []
    for im in images:
        camera = rec.camera(im.camera_id)
        path = image_dir / im.name
        if check_images:
            _check_image(path, (camera.width, camera.height))
        views.append(View(name=im.name, image_path=path, width=int(camera.width),
                          height=int(camera.height), K=colmap_camera_to_K(camera),
                          T=_pose_matrix(im),
                          point_ids=np.array(sorted(observed[im.image_id]), dtype=np.int64),
                          camera_id=int(im.camera_id)))
    return Scene(views=views, points=points if len(points) else None,
                 point_colors=colors if len(points) else None)


def _check_image(path: Path, size: tuple[int, int]) -> None:
    from ..io.images import image_size  # noqa: PLC0415

    if not path.is_file():
        raise WorkspaceError(f"image {path.name!r} of the COLMAP model is missing", path,
                             "pass the image folder the model was made from (for an undistorted "
                             "model: its images/ folder)")
    actual = image_size(path)
    if actual != tuple(int(s) for s in size):
        raise WorkspaceError(
            f"image {path.name!r} is {actual[0]}x{actual[1]} but its COLMAP camera is "
            f"{size[0]}x{size[1]}", path,
            "pass the images the model was made from (undistorted images for an undistorted model)")


# --------------------------------------------------------------------------- writing

def _camera_ids(scene: Scene) -> list[int]:
    """A COLMAP camera id per view: ``View.camera_id`` when views sharing it share intrinsics."""
    used: dict[int, tuple] = {}
    ids: list[int] = []
    next_id = max([v.camera_id for v in scene.views if v.camera_id is not None] + [0]) + 1
    for v in scene.views:
        key = (v.width, v.height, tuple(np.round(v.K.ravel(), 12)))
        cid = v.camera_id
        if cid is None or cid <= 0 or (cid in used and used[cid] != key):
            cid, next_id = next_id, next_id + 1
        used[cid] = key
        ids.append(int(cid))
    return ids


def _pinhole_camera(pycolmap, camera_id: int, view: View):
    K = view.K
    if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]) or np.any(K[2] != [0, 0, 1]) or K[1, 0] != 0:
        raise ValueError(f"view {view.name!r}: K is not a pinhole matrix without skew:\n{K}")
    params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
    return pycolmap.Camera(camera_id=camera_id, model=pycolmap.CameraModelId.PINHOLE,
                           width=int(view.width), height=int(view.height), params=params)


def reconstruction_from_scene(scene: Scene):
    """A pycolmap.Reconstruction of a Scene: PINHOLE cameras, image id = view index + 1.

    Each view's observations are its ``point_ids`` projected into it (points behind the
    camera are left out), so tracks and 2D points agree with the poses exactly; point3D id =
    point index + 1. Points without observations are kept with empty tracks.
    """
    pycolmap = import_pycolmap()
    rec = pycolmap.Reconstruction()
    points = np.zeros((0, 3)) if scene.points is None else np.asarray(scene.points, dtype=np.float64).reshape(-1, 3)
    colors = (np.zeros((len(points), 3), np.uint8)
              if scene.point_colors is None else np.asarray(scene.point_colors, dtype=np.uint8))
    camera_ids = _camera_ids(scene)
    for view, cid in zip(scene.views, camera_ids):
        if not rec.exists_camera(cid):
            rec.add_camera_with_trivial_rig(_pinhole_camera(pycolmap, cid, view))

    tracks: dict[int, list[tuple[int, int]]] = {}
    for i, (view, cid) in enumerate(zip(scene.views, camera_ids)):
        image_id = i + 1
        ids = np.zeros(0, np.int64) if view.point_ids is None else np.asarray(view.point_ids, dtype=np.int64)
        if len(ids) and (ids.min() < 0 or ids.max() >= len(points)):
            raise ValueError(f"view {view.name!r}: point_ids outside [0, {len(points)})")
        cam_pts = points[ids] @ view.R.T + view.t  # M,3
        front = cam_pts[:, 2] > 0
        ids, cam_pts = ids[front], cam_pts[front]
        pix = cam_pts @ view.K.T  # M,3
        xy = pix[:, :2] / pix[:, 2:3] + 0.5  # M,2 in COLMAP's pixel convention
        image = pycolmap.Image(name=view.name, keypoints=xy.reshape(-1, 2), camera_id=cid,
                               image_id=image_id)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(view.R), view.t)
        rec.add_image_with_trivial_frame(image, pose)
        for k, pid in enumerate(ids):
            tracks.setdefault(int(pid), []).append((image_id, k))
    if points is not None:
        for p in range(len(points)):
            track = pycolmap.Track()
            for image_id, k in tracks.get(p, []):
                track.add_element(image_id, k)
            new_id = rec.add_point3D(points[p], track, colors[p])
            assert new_id == p + 1, "pycolmap assigns point3D ids in order"
    return rec


def write_colmap_model(scene: Scene, path: str | Path, binary: bool = True) -> Path:
    """Write ``scene`` as a COLMAP sparse model folder (see :func:`write_reconstruction`)."""
    return write_reconstruction(reconstruction_from_scene(scene), path, binary)
