"""Similarity alignment of two frames (SfM output vs. ground truth), numpy."""
from __future__ import annotations

import numpy as np

from ..errors import InputError


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising ``sum |s R src_i + t - dst_i|^2`` (Umeyama 1991).

    src (N,3), dst (N,3) with N >= 3 non-collinear points -> s float, R (3,3) proper rotation,
    t (3,). With ``with_scale=False`` s is 1 (a rigid fit).
    """
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise InputError(f"alignment needs two (N,3) point sets with N >= 3, got {src.shape} and {dst.shape}")
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, D, Vt = np.linalg.svd(b.T @ a / len(src))
    E = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        E[2, 2] = -1
    R = U @ E @ Vt
    var = (a ** 2).sum(1).mean()
    s = float(np.trace(np.diag(D) @ E) / var) if with_scale and var > 0 else 1.0
    return s, R, md - s * R @ ms


def apply_similarity(points: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """points (N,3) -> (N,3) ``s R p + t``."""
    return np.asarray(points, np.float64) @ (s * R).T + t


def align_cameras(centers_src: dict[str, np.ndarray], centers_dst: dict[str, np.ndarray]
                  ) -> tuple[float, np.ndarray, np.ndarray, list[str]]:
    """Similarity taking camera centres of one reconstruction onto another, matched by image name.

    Returns (s, R, t, names used). Raises InputError when fewer than 3 names are shared.
    """
    names = sorted(set(centers_src) & set(centers_dst))
    if len(names) < 3:
        raise InputError(f"only {len(names)} camera(s) shared by name between the two reconstructions; "
                         "alignment needs at least 3", fix="check that both use the same image names")
    src = np.array([centers_src[n] for n in names])
    dst = np.array([centers_dst[n] for n in names])
    s, R, t = umeyama(src, dst)
    return s, R, t, names
