"""The MVSNet folder layout (DTU, Tanks and Temples, BlendedMVS test sets; MVSFormer's input).

::

    folder/
      images/00000000.jpg       view 0 (any supported image suffix)
      cams/00000000_cam.txt     its camera
      pair.txt                  ranked source views of every view
      names.json                (ours, optional) {"00000000": "original name.jpg", ...}

A cam file::

    extrinsic
    r11 r12 r13 t1              4x4 world-to-camera
    ...
    0 0 0 1

    intrinsic
    fx 0 cx                     3x3 K
    0 fy cy
    0 0 1

    DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]

The written layout puts the matrices on lines 2-5 and 8-10 and the depth line on line 12,
the fixed positions MVSNet-style readers (MVSFormer's included) index into.

**K convention.** An MVSNet cam file's K is taken to be in our convention (centre of the
top-left pixel at (0,0)), with no half-pixel shift either way; the datasets and the common
COLMAP converter write COLMAP's principal point unchanged, which is a 0.5 px difference
that these files cannot express.

**Depth range.** ``DEPTH_INTERVAL = (DEPTH_MAX - DEPTH_MIN) / (DEPTH_NUM - 1)``: the far
plane is ``DEPTH_MAX`` when present, else ``DEPTH_MIN + DEPTH_INTERVAL * (DEPTH_NUM - 1)``
(``DEPTH_NUM`` defaulting to 192 when absent).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FormatError, InputError
from .atomic import write_text_atomic

DEFAULT_DEPTH_NUM = 192
"""Depth hypotheses assumed for cam files whose depth line gives no DEPTH_NUM."""

CAM_NAME = re.compile(r"^(\d+)_cam\.txt$")


@dataclass
class MvsnetCam:
    """The content of one MVSNet cam file."""

    T: np.ndarray
    """(4,4) float64 world-to-camera pose."""
    K: np.ndarray
    """(3,3) float64 intrinsics (our convention, see the module docstring)."""
    depth_min: float
    depth_interval: float
    depth_num: int | None = None
    depth_max: float | None = None

    def __post_init__(self) -> None:
        self.T = np.asarray(self.T, dtype=np.float64).reshape(4, 4)
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)

    def depth_range(self, default_depth_num: int = DEFAULT_DEPTH_NUM) -> tuple[float, float]:
        """(near, far): DEPTH_MAX when given, else min + interval * (num - 1)."""
        if self.depth_max is not None:
            return float(self.depth_min), float(self.depth_max)
        num = self.depth_num if self.depth_num is not None else default_depth_num
        return float(self.depth_min), float(self.depth_min + self.depth_interval * (num - 1))


# --------------------------------------------------------------------------- cam files

def _number(x: float) -> str:
    return repr(float(x))


def write_cam_file(path: str | Path, cam: MvsnetCam) -> Path:
    """Write a cam file atomically (matrices at the fixed line positions MVSNet readers expect)."""
    lines = ["extrinsic"]
    lines += [" ".join(_number(v) for v in row) for row in cam.T]
    lines += ["", "intrinsic"]
    lines += [" ".join(_number(v) for v in row) for row in cam.K]
    lines.append("")
    depth = [_number(cam.depth_min), _number(cam.depth_interval)]
    if cam.depth_num is not None:
        depth.append(str(int(cam.depth_num)))
        if cam.depth_max is not None:
            depth.append(_number(cam.depth_max))
    elif cam.depth_max is not None:
        raise ValueError("an MVSNet cam file cannot hold DEPTH_MAX without DEPTH_NUM")
    lines.append(" ".join(depth))
    return write_text_atomic(path, "\n".join(lines) + "\n")


def _read_text(path: Path, what: str) -> str:
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError as e:
        raise InputError(f"{what} not found", path) from e
    except OSError as e:
        raise InputError(f"cannot read {what}: {e.strerror}", path) from e


class _Lines:
    """Non-blank lines of a text file with their 1-based line numbers, for error messages."""

    def __init__(self, text: str, path: Path, what: str):
        self.items = [(i, line.strip()) for i, line in enumerate(text.splitlines(), start=1)
                      if line.strip()]
        self.pos = 0
        self.path = path
        self.what = what
        self.last_line = len(text.splitlines())

    def error(self, number: int, message: str) -> FormatError:
        return FormatError(f"malformed {self.what}, line {number}: {message}", self.path)

    def next(self, expected: str) -> tuple[int, str]:
        if self.pos >= len(self.items):
            raise self.error(self.last_line + 1, f"file ends where {expected} was expected")
        item = self.items[self.pos]
        self.pos += 1
        return item

    def numbers(self, count: int | tuple[int, int], expected: str) -> tuple[int, list[float]]:
        number, line = self.next(expected)
        lo, hi = (count, count) if isinstance(count, int) else count
        try:
            values = [float(w) for w in line.split()]
        except ValueError:
            raise self.error(number, f"expected {expected}, got {line[:60]!r}") from None
        if not lo <= len(values) <= hi:
            raise self.error(number, f"expected {expected}, got {len(values)} numbers")
        if not all(np.isfinite(values)):
            raise self.error(number, f"non-finite number in {line[:60]!r}")
        return number, values


def read_cam_file(path: str | Path) -> MvsnetCam:
    """Parse an MVSNet cam file; FormatError naming the line on any malformed content."""
    path = Path(path)
    lines = _Lines(_read_text(path, "MVSNet cam file"), path, "MVSNet cam file")

    def keyword(word: str) -> None:
        number, line = lines.next(f"the keyword {word!r}")
        if line.lower() != word:
            raise lines.error(number, f"expected the keyword {word!r}, got {line[:60]!r}")

    keyword("extrinsic")
    T = np.array([lines.numbers(4, "4 numbers of the 4x4 extrinsic")[1] for _ in range(4)])
    keyword("intrinsic")
    K = np.array([lines.numbers(3, "3 numbers of the 3x3 intrinsic")[1] for _ in range(3)])
    number, depth = lines.numbers((2, 4), "DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]")
    if lines.pos < len(lines.items):
        extra_number, extra = lines.items[lines.pos]
        raise lines.error(extra_number, f"unexpected content after the depth line: {extra[:60]!r}")
    depth_num = None
    if len(depth) >= 3:
        if depth[2] != int(depth[2]) or depth[2] < 2:
            raise lines.error(number, f"DEPTH_NUM must be an integer >= 2, got {depth[2]}")
        depth_num = int(depth[2])
    return MvsnetCam(T=T, K=K, depth_min=depth[0], depth_interval=depth[1], depth_num=depth_num,
                     depth_max=depth[3] if len(depth) == 4 else None)


# --------------------------------------------------------------------------- pair files

Pairs = list[tuple[int, list[tuple[int, float]]]]
"""[(reference view id, [(source view id, score), ...best first]), ...] in file order."""


def write_pair_file(path: str | Path, pairs: Pairs) -> Path:
    """Write ``pair.txt`` atomically; returns the path."""
    lines = [str(len(pairs))]
    for ref, sources in pairs:
        lines.append(str(int(ref)))
        lines.append(" ".join([str(len(sources))] + [f"{int(s)} {_number(score)}" for s, score in sources]))
    return write_text_atomic(path, "\n".join(lines) + "\n")


def read_pair_file(path: str | Path) -> Pairs:
    """Parse ``pair.txt``; FormatError naming the line on malformed content."""
    path = Path(path)
    lines = _Lines(_read_text(path, "MVSNet pair file"), path, "MVSNet pair file")
    number, line = lines.next("the number of views")
    if not line.isdigit():
        raise lines.error(number, f"expected the number of views, got {line[:60]!r}")
    pairs: Pairs = []
    for _ in range(int(line)):
        number, line = lines.next("a reference view id")
        if not line.isdigit():
            raise lines.error(number, f"expected a reference view id, got {line[:60]!r}")
        ref = int(line)
        number, line = lines.next(f"the source list of view {ref}")
        words = line.split()
        try:
            count = int(words[0])
            ids = [int(w) for w in words[1::2]]
            scores = [float(w) for w in words[2::2]]
        except (ValueError, IndexError):
            raise lines.error(number, f"expected 'COUNT id score ...', got {line[:60]!r}") from None
        if count < 0 or len(words) != 1 + 2 * count:
            raise lines.error(number, f"source count {count} does not match {len(words) - 1} "
                                      "values (expected 2 per source)")
        pairs.append((ref, list(zip(ids, scores))))
    if lines.pos < len(lines.items):
        extra_number, extra = lines.items[lines.pos]
        raise lines.error(extra_number, f"more views than the count on line 1: {extra[:60]!r}")
    return pairs
