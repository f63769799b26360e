"""Private stand-in for ``mvsrecon.io.colmap_model.write_colmap_model`` (not written yet).

Writes a :class:`~mvsrecon.scene.model.Scene` as a COLMAP model with pycolmap: one PINHOLE
camera per distinct intrinsics (principal point shifted by +0.5 into COLMAP's convention),
the poses, the points, and for every view the observations of ``view.point_ids`` at their
exact projections. Remove this module once the shared writer exists.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from ..scene.model import Scene


def write_colmap_model(scene: Scene, path: str | Path, binary: bool = True) -> Path:
    import pycolmap  # noqa: PLC0415

    path = Path(path)
    rec = pycolmap.Reconstruction()
    cam_ids: dict[tuple, int] = {}
    points = np.zeros((0, 3)) if scene.points is None else scene.points
    colours = np.zeros((len(points), 3), np.uint8) if scene.point_colors is None else scene.point_colors
    tracks: list[list[tuple[int, int]]] = [[] for _ in range(len(points))]
    for i, v in enumerate(scene.views):
        key = (v.width, v.height, *np.round(v.K[[0, 1, 0, 1], [0, 1, 2, 2]], 12))
        if key not in cam_ids:
            cam_ids[key] = len(cam_ids) + 1
            fx, fy, cx, cy = v.K[0, 0], v.K[1, 1], v.K[0, 2], v.K[1, 2]
            rec.add_camera_with_trivial_rig(pycolmap.Camera(
                model="PINHOLE", width=v.width, height=v.height, params=[fx, fy, cx + 0.5, cy + 0.5],
                camera_id=cam_ids[key]))
        ids = np.zeros(0, np.int64) if v.point_ids is None else np.asarray(v.point_ids, np.int64)
        cam = points[ids] @ v.R.T + v.t  # n,3
        pix = cam @ v.K.T
        xy = pix[:, :2] / pix[:, 2:3] + 0.5  # COLMAP convention
        image = pycolmap.Image(name=v.name, keypoints=xy.reshape(-1, 2), camera_id=cam_ids[key], image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(v.R), v.t))
        for k, pid in enumerate(ids):
            tracks[pid].append((i + 1, k))
    for pid, obs in enumerate(tracks):
        if not obs:
            continue
        track = pycolmap.Track()
        for image_id, k in obs:
            track.add_element(image_id, k)
        rec.add_point3D(points[pid], track, colours[pid])
    rec.update_point_3d_errors()
    tmp = path.with_name(f".{path.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    if binary:
        rec.write_binary(str(tmp))
    else:
        rec.write_text(str(tmp))
    if path.exists():
        shutil.rmtree(path)
    tmp.rename(path)
    return path
