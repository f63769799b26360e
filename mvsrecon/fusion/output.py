"""Writing a fused cloud: binary PLY plus COLMAP's ``.vis`` visibility file (:mod:`mvsrecon.io.vis`).

``fused.ply``: ``x y z`` float, ``nx ny nz`` float (when the workspace has normal maps),
``red green blue`` uchar, then ``confidence`` float and ``num_views`` (uchar, or float when a
voxel-merged point has more than 255 views): the layout COLMAP's ``WriteBinaryPlyPoints``
writes, with two extra properties that COLMAP's reader skips. The ``.vis`` image indices are
positions in ``Scene.views``, which is COLMAP's image list when the workspace's ``sparse/``
model stores the images in view order (as the depth stage writes it).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io.ply import write_ply_parts
from ..io.vis import vis_path, write_vis_parts
from .core import FusedPoints


def write_fused(path: str | Path, points: FusedPoints | list[FusedPoints]) -> Path:
    """Write ``points`` (one cloud, or its parts in order) as ``path`` (binary PLY) and
    ``path.vis``, each atomically, one part at a time; returns ``path``."""
    path = Path(path)
    parts = [points] if isinstance(points, FusedPoints) else list(points)
    if not parts:
        raise ValueError("write_fused needs a cloud or at least one part (which may be empty)")
    counts_u8 = max((int(p.vis_counts.max()) for p in parts if len(p)), default=0) <= 255
    write_ply_parts(path, [{"xyz": p.xyz, "rgb": p.rgb, "normals": p.normals,
                            "extra": {"confidence": p.confidence.astype(np.float32),
                                      "num_views": p.vis_counts.astype(np.uint8) if counts_u8 else p.vis_counts}}
                           for p in parts])
    write_vis_parts(vis_path(path), [(p.vis_counts, p.vis_indices) for p in parts])
    return path
