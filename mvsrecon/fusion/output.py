"""Writing a fused cloud: binary PLY plus COLMAP's ``.vis`` visibility file.

``fused.ply``: ``x y z`` float, ``nx ny nz`` float (when the workspace has normal maps),
``red green blue`` uchar, then ``confidence`` float and ``num_views`` (uchar, or float when a
voxel-merged point has more than 255 views): the layout COLMAP's ``WriteBinaryPlyPoints``
writes, with two extra properties that COLMAP's reader skips.

``fused.ply.vis`` (COLMAP's ``WritePointsVisibility``), little-endian: ``uint64`` number of
points, then per point ``uint32`` number of visible images followed by that many ``uint32``
image indices. COLMAP's meshers read the indices as positions in its dense model's image list
(the registered images of ``sparse/``, in their stored order); ours are positions in
``Scene.views``, which is the same list when the workspace's ``sparse/`` model stores the
images in view order (as the depth stage writes it).
"""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from ..errors import FormatError, InputError
from ..io.atomic import atomic_path
from .core import FusedPoints


def vis_path(ply_path: str | Path) -> Path:
    p = Path(ply_path)
    return p.with_name(p.name + ".vis")


def _vis_body(counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """counts (P,), indices (sum(counts),) -> the .vis body after its header: per point its
    count, then its indices, as little-endian uint32."""
    counts = np.asarray(counts, dtype=np.int64)
    indices = np.asarray(indices, dtype=np.int64)
    if counts.sum() != indices.size:
        raise ValueError(f"visibility counts sum to {counts.sum()} but {indices.size} indices were given")
    P = counts.size
    body = np.zeros(P + indices.size, dtype="<u4")  # np.zeros: see fusion.workspace.ViewBank
    starts = np.arange(P) + np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    is_count = np.zeros(body.size, bool)
    is_count[starts] = True
    body[is_count] = counts
    body[~is_count] = indices
    return body


def vis_bytes(counts: np.ndarray, indices: np.ndarray) -> bytes:
    """Encode visibility lists: counts (P,), indices (sum(counts),) -> COLMAP ``.vis`` bytes."""
    return struct.pack("<Q", np.asarray(counts).size) + _vis_body(counts, indices).tobytes()


def write_vis(path: str | Path, counts: np.ndarray, indices: np.ndarray) -> Path:
    """Write a COLMAP ``fused.ply.vis`` file atomically; returns the path."""
    return write_vis_parts(path, [(counts, indices)])


def write_vis_parts(path: str | Path, parts: list[tuple[np.ndarray, np.ndarray]]) -> Path:
    """Write the visibility lists of ``parts`` ((counts, indices) each, in order) as one
    ``.vis`` file, atomically, encoding one part at a time; returns the path."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(struct.pack("<Q", sum(np.asarray(counts).size for counts, _ in parts)))
            for counts, indices in parts:
                f.write(_vis_body(counts, indices).data)
    return Path(path)


def read_vis(path: str | Path) -> list[np.ndarray]:
    """Read a COLMAP ``.vis`` file: one (n_i,) uint32 array of image indices per point."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read visibility file: {e.strerror or e}", path) from e
    if len(data) < 8:
        raise FormatError("visibility file is truncated (no point count)", path)
    (P,) = struct.unpack_from("<Q", data, 0)
    words = np.frombuffer(data, dtype="<u4", offset=8)
    out, pos = [], 0
    for _ in range(P):
        if pos >= words.size:
            raise FormatError(f"visibility file is truncated (header says {P} points)", path)
        n = int(words[pos])
        if pos + 1 + n > words.size:
            raise FormatError(f"visibility file is truncated (header says {P} points)", path)
        out.append(words[pos + 1:pos + 1 + n].copy())
        pos += 1 + n
    if pos != words.size:
        raise FormatError("visibility file has trailing data", path)
    return out


def write_fused(path: str | Path, points: FusedPoints | list[FusedPoints]) -> Path:
    """Write ``points`` (one cloud, or its parts in order) as ``path`` (binary PLY) and
    ``path.vis``, each atomically, one part at a time; returns ``path``."""
    from ..io.ply import write_ply_parts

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
