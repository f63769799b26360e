"""COLMAP dense depth and normal maps (``stereo/depth_maps/*.bin``, ``stereo/normal_maps/*.bin``).

Layout (as COLMAP's ``DepthMap::Read`` / ``NormalMap::Read`` expect): an ASCII header
``W&H&C&`` followed by little-endian float32 data stored channel by channel, each channel
row by row with the column fastest, i.e. element (y, x, c) is at flat index
``c*W*H + y*W + x``. Depth maps have C=1, normal maps C=3.

Note: ``pycolmap.NormalMap.from_array`` / ``to_array`` treat that buffer as pixel-interleaved,
so they scramble the channels of real COLMAP normal maps; use these functions instead.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import FormatError, InputError
from .atomic import write_bytes_atomic

_HEADER = re.compile(rb"\s*(\d+)\s*&\s*(\d+)\s*&\s*(\d+)\s*&")
_MAX_HEADER_BYTES = 64


def read_colmap_array(path: str | Path) -> np.ndarray:
    """Read a COLMAP dense ``.bin`` map.

    Returns (H,W) float32 when the file has one channel (depth), (H,W,C) float32 otherwise
    (normals: C=3). Raises FormatError when the header is not ``W&H&C&`` or the sizes do not
    match the number of data bytes.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError as e:
        raise InputError("COLMAP depth/normal map not found", path) from e
    except OSError as e:
        raise InputError(f"cannot read COLMAP depth/normal map: {e.strerror}", path) from e
    match = _HEADER.match(data[:_MAX_HEADER_BYTES])
    if match is None:
        raise FormatError("not a COLMAP depth/normal map: the header is not 'W&H&C&'", path,
                          "pass a file from COLMAP's stereo/depth_maps or stereo/normal_maps folder")
    width, height, channels = (int(g) for g in match.groups())
    offset = match.end()
    expected = width * height * channels * 4
    payload = len(data) - offset
    if width == 0 or height == 0 or channels == 0 or payload != expected:
        raise FormatError(
            f"COLMAP map header says {width}x{height}x{channels} float32 ({expected} bytes) "
            f"but the file holds {payload} data bytes", path,
            "the file is truncated or corrupt: re-run the depth stage for this view")
    planes = np.frombuffer(data, dtype="<f4", offset=offset).reshape(channels, height, width)
    if channels == 1:
        return planes[0].astype(np.float32)  # H,W
    return np.ascontiguousarray(planes.transpose(1, 2, 0), dtype=np.float32)  # H,W,C


def colmap_array_bytes(array: np.ndarray) -> bytes:
    """Encode (H,W) or (H,W,C) data in COLMAP's dense-map layout (header + planar float32)."""
    array = np.asarray(array)
    if array.ndim == 2:
        planes = array[None]  # 1,H,W
    elif array.ndim == 3:
        planes = array.transpose(2, 0, 1)  # C,H,W
    else:
        raise ValueError(f"COLMAP maps are (H,W) or (H,W,C) arrays, got shape {array.shape}")
    channels, height, width = planes.shape
    header = f"{width}&{height}&{channels}&".encode()
    return header + np.ascontiguousarray(planes, dtype="<f4").tobytes()


def write_colmap_array(path: str | Path, array: np.ndarray) -> Path:
    """Write (H,W) (depth) or (H,W,C) (normals) data as a COLMAP dense ``.bin``, atomically."""
    return write_bytes_atomic(path, colmap_array_bytes(array))
