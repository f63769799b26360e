"""COLMAP's point visibility file, ``fused.ply.vis`` (``WritePointsVisibility``).

Little-endian: ``uint64`` number of points, then per point ``uint32`` number of visible images
followed by that many ``uint32`` image indices. COLMAP's meshers read the indices as positions in
its dense model's image list (the registered images of ``sparse/``, in their stored order).
"""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from ..errors import FormatError, InputError
from .atomic import atomic_path


def vis_path(ply_path: str | Path) -> Path:
    """Where the visibility file of the cloud ``ply_path`` lives: beside it, ``NAME.ply.vis``."""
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


def write_vis(path: str | Path, counts: np.ndarray, indices: np.ndarray) -> Path:
    """Write the visibility lists counts (P,), indices (sum(counts),) as ``path``, atomically."""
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
    """Read a ``.vis`` file: one (n_i,) uint32 array of image indices per point."""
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
