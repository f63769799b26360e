"""PFM (portable float map) images: grayscale ``Pf`` (H,W) and colour ``PF`` (H,W,3).

Layout: ``PF|Pf``, whitespace, ``W H``, whitespace, ``scale``, one whitespace byte, then
float32 data whose byte order is little-endian when ``scale < 0`` and big-endian otherwise.
Rows are stored bottom-up (the first stored row is the bottom image row); the colour
channels of a pixel are interleaved. We read both byte orders and write little-endian with
``scale = -1``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FormatError, InputError
from .atomic import write_bytes_atomic

_WHITESPACE = b" \t\r\n\v\f"


def _header_tokens(data: bytes, count: int, path: Path) -> tuple[list[bytes], int]:
    """Split the first ``count`` whitespace-separated tokens of a PFM header.

    Returns (tokens, offset of the first data byte), the data starting after exactly one
    whitespace byte that follows the last token.
    """
    tokens: list[bytes] = []
    i, n = 0, len(data)
    while len(tokens) < count:
        while i < n and data[i] in _WHITESPACE:
            i += 1
        start = i
        while i < n and data[i] not in _WHITESPACE and i - start < 64:
            i += 1
        if i == start or i >= n:
            raise FormatError("PFM header is truncated or malformed", path,
                              "the file must start with 'PF' or 'Pf', then 'W H' and a scale")
        tokens.append(data[start:i])
    return tokens, i + 1  # skip the single whitespace byte after the scale


def read_pfm(path: str | Path, *, copy: bool = True) -> np.ndarray:
    """Read a PFM file into (H,W) (``Pf``) or (H,W,3) (``PF``) float32, top row first.

    ``copy=False``: a read-only view of the file's bytes instead (rows flipped by striding, the
    file's byte order), for a caller that copies it into its own array anyway."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError as e:
        raise InputError("PFM file not found", path) from e
    except OSError as e:
        raise InputError(f"cannot read PFM file: {e.strerror}", path) from e
    if data[:2] not in (b"PF", b"Pf"):
        raise FormatError("not a PFM file (does not start with 'PF' or 'Pf')", path)
    tokens, offset = _header_tokens(data, 4, path)
    magic = tokens[0]
    if magic not in (b"PF", b"Pf"):
        raise FormatError(f"bad PFM magic {magic[:8]!r}", path)
    try:
        width, height, scale = int(tokens[1]), int(tokens[2]), float(tokens[3])
    except ValueError as e:
        raise FormatError(f"bad PFM header values {b' '.join(tokens[1:]).decode(errors='replace')!r}",
                          path) from e
    if width <= 0 or height <= 0 or scale == 0:
        raise FormatError(f"bad PFM header: width {width}, height {height}, scale {scale}", path)
    channels = 3 if magic == b"PF" else 1
    expected = width * height * channels * 4
    payload = len(data) - offset
    if payload < expected:
        raise FormatError(f"PFM file is truncated: header says {width}x{height}x{channels} "
                          f"float32 ({expected} bytes) but {payload} bytes follow", path)
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    array = np.frombuffer(data, dtype=dtype, count=width * height * channels, offset=offset)
    shape = (height, width, 3) if channels == 3 else (height, width)
    if not copy:
        return array.reshape(shape)[::-1]
    return np.ascontiguousarray(array.reshape(shape)[::-1], dtype=np.float32)


def write_pfm(path: str | Path, array: np.ndarray) -> Path:
    """Write (H,W), (H,W,1) or (H,W,3) data as a little-endian float32 PFM, atomically."""
    array = np.asarray(array)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[..., 0]
    if array.ndim == 2:
        magic = b"Pf"
    elif array.ndim == 3 and array.shape[2] == 3:
        magic = b"PF"
    else:
        raise ValueError(f"PFM stores (H,W) or (H,W,3) arrays, got shape {array.shape}")
    height, width = array.shape[:2]
    header = magic + b"\n" + f"{width} {height}\n-1.0\n".encode()
    body = np.ascontiguousarray(array[::-1], dtype="<f4").tobytes()
    return write_bytes_atomic(path, header + body)
