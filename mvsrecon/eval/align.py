"""Bring a reconstruction in an SfM frame into the ground truth's frame.

SfM recovers cameras up to a similarity; a synthetic scene's ``gt/scene.json`` holds the true
cameras. :func:`sfm_to_gt_similarity` fits the similarity (Umeyama) from the SfM camera
centres to the true ones, matched by image name, so a fused cloud can be scored against the GT.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..geometry.align import align_cameras, apply_similarity


def find_model(path: str | Path) -> Path:
    """The COLMAP model folder of ``path``: a model folder, an ``mvsrecon run``/``sfm`` output
    (``sparse/``), a dense workspace (``sparse/``) or a folder with ``sparse/0``."""
    path = Path(path)
    for cand in (path, path / "sparse", path / "sparse" / "0", path / "dense" / "sparse"):
        if (cand / "images.bin").is_file() or (cand / "images.txt").is_file():
            return cand
    raise InputError("no COLMAP model found to align with", path,
                     "pass the output folder of `mvsrecon run`/`sfm`, or a COLMAP model folder")


def model_centers(model_dir: str | Path) -> dict[str, np.ndarray]:
    """{image name: (3,) camera centre} of the registered images of a COLMAP model."""
    from ..io.colmap_model import read_colmap_model

    rec = read_colmap_model(model_dir)
    out = {}
    for im in rec.images.values():
        if im.has_pose:
            pose = im.cam_from_world()
            R = np.asarray(pose.rotation.matrix())
            out[im.name] = -R.T @ np.asarray(pose.translation)
    return out


def sfm_to_gt_similarity(model: str | Path, gt_cameras: list[dict]) -> tuple[float, np.ndarray, np.ndarray, dict[str, Any]]:
    """(s, R, t, info) mapping the SfM frame of ``model`` onto the GT frame of ``gt_cameras``.

    ``info`` has the cameras used and the RMS camera-centre residual after alignment.
    """
    src = model_centers(find_model(model))
    dst = {c["name"]: np.asarray(c["center"], np.float64) if "center" in c
           else -np.asarray(c["T"])[:3, :3].T @ np.asarray(c["T"])[:3, 3] for c in gt_cameras}
    s, R, t, names = align_cameras(src, dst)
    moved = apply_similarity(np.array([src[n] for n in names]), s, R, t)
    rms = float(np.sqrt(((moved - np.array([dst[n] for n in names])) ** 2).sum(1).mean()))
    return s, R, t, {"aligned_cameras": len(names), "alignment_rms": rms, "alignment_scale": s}


def align_points(points: np.ndarray, model: str | Path, gt_cameras: list[dict] | None
                 ) -> tuple[np.ndarray, dict[str, Any]]:
    """``points`` (N,3) in the SfM frame of ``model`` moved into the GT frame; with the fit's info."""
    if not gt_cameras:
        raise InputError("alignment needs the ground-truth cameras (a synthetic scene's gt/scene.json)",
                         fix="pass a synthetic scene's gt/ folder as the ground truth, or leave out --align")
    s, R, t, info = sfm_to_gt_similarity(model, gt_cameras)
    return apply_similarity(points, s, R, t), info
