"""Voxel merging of a fused cloud (``FusionConfig.voxel``)."""
from __future__ import annotations

import numpy as np

from .types import FusedPoints


def voxel_merge(points: FusedPoints, voxel: float) -> FusedPoints:
    """Merge the points of each ``voxel``-sized cell: mean position, colour and confidence,
    normalised summed normal, union of the visibility lists."""
    if len(points) == 0:
        return points
    keys = np.floor(points.xyz.astype(np.float64) / voxel).astype(np.int64)  # P,3
    keys -= keys.min(axis=0)
    span = keys.max(axis=0).astype(np.float64) + 1
    if float(np.prod(span)) < 2.0 ** 62:
        code = (keys[:, 0] * int(span[1]) + keys[:, 1]) * int(span[2]) + keys[:, 2]
        _, group, counts = np.unique(code, return_inverse=True, return_counts=True)
    else:
        _, group, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    group = group.reshape(-1)
    G = counts.size
    mean = lambda a: np.stack([np.bincount(group, weights=a[:, c], minlength=G) for c in range(a.shape[1])], 1)  # noqa: E731
    xyz = (mean(points.xyz.astype(np.float64)) / counts[:, None]).astype(np.float32)
    rgb = np.clip(np.round(mean(points.rgb.astype(np.float64)) / counts[:, None]), 0, 255).astype(np.uint8)
    confidence = (np.bincount(group, weights=points.confidence, minlength=G) / counts).astype(np.float32)
    normals = None
    if points.normals is not None:
        n = mean(points.normals.astype(np.float64))
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        normals = (n / np.maximum(norm, 1e-12)).astype(np.float32)
    owner = np.repeat(np.arange(len(points)), points.vis_counts.astype(np.int64))
    n_views = int(points.vis_indices.max()) + 1 if points.vis_indices.size else 1
    pair = np.unique(group[owner].astype(np.int64) * n_views + points.vis_indices.astype(np.int64))
    vis_counts = np.bincount(pair // n_views, minlength=G).astype(np.uint32)
    vis_indices = (pair % n_views).astype(np.uint32)
    return FusedPoints(xyz, rgb, normals, confidence, vis_counts, vis_indices)
