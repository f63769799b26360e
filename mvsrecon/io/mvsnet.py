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

**names.json.** ``save_mvsnet_scene`` always writes it so that a round trip keeps the
original image names (other MVSNet readers ignore it); without it, a view's name is its
image file name.
"""
from __future__ import annotations

import json
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import FormatError, InputError, WorkspaceError
from ..scene.model import Scene, View
from .atomic import atomic_path, write_json_atomic, write_text_atomic
from .images import (IMAGE_EXTENSIONS, exif_orientation, image_size, is_image_file, read_image,
                     write_image)

DEFAULT_DEPTH_NUM = 192
"""Depth hypotheses assumed for cam files whose depth line gives no DEPTH_NUM."""

_CAM_NAME = re.compile(r"^(\d+)_cam\.txt$")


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

    @classmethod
    def from_view(cls, view: View, depth_num: int = DEFAULT_DEPTH_NUM) -> "MvsnetCam":
        """The cam file of a view with a known depth range (``depth_num`` >= 2 planes)."""
        if view.depth_range is None:
            raise WorkspaceError(f"view {view.name!r} has no depth range; MVSNet cams need one",
                                 view.image_path,
                                 "compute depth ranges first (scene preparation) before exporting")
        if depth_num < 2:
            raise ValueError(f"depth_num must be >= 2, got {depth_num}")
        near, far = (float(d) for d in view.depth_range)
        return cls(T=view.T, K=view.K, depth_min=near, depth_interval=(far - near) / (depth_num - 1),
                   depth_num=int(depth_num), depth_max=far)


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


# --------------------------------------------------------------------------- scenes

def _view_images(image_dir: Path) -> dict[int, Path]:
    """{view id: image path} for files named with a number, e.g. ``00000012.jpg``."""
    found: dict[int, Path] = {}
    for p in sorted(image_dir.iterdir()):
        if p.is_file() and is_image_file(p) and p.stem.isdigit():
            found.setdefault(int(p.stem), p)
    return found


def load_mvsnet_scene(folder: str | Path, *, default_depth_num: int = DEFAULT_DEPTH_NUM) -> Scene:
    """Read an MVSNet folder (``cams/``, ``images/``, optional ``pair.txt`` and ``names.json``).

    Views are ordered by view id; sources are mapped from view ids to view indices (sources
    naming views that are absent are dropped). Image sizes come from the image headers.
    """
    folder = Path(folder)
    cam_dir, image_dir = folder / "cams", folder / "images"
    if not folder.is_dir():
        raise InputError("MVSNet folder not found", folder)
    for sub in (cam_dir, image_dir):
        if not sub.is_dir():
            raise WorkspaceError(f"not an MVSNet folder: no {sub.name}/ folder", folder,
                                 "an MVSNet folder holds cams/, images/ and pair.txt")
    cams: dict[int, Path] = {}
    for p in cam_dir.iterdir():
        m = _CAM_NAME.match(p.name)
        if m:
            cams[int(m.group(1))] = p
    if not cams:
        raise WorkspaceError("no cam files (NNNNNNNN_cam.txt) in cams/", cam_dir)
    images = _view_images(image_dir)
    names: dict[str, str] = {}
    names_path = folder / "names.json"
    if names_path.is_file():
        try:
            names = {str(k): str(v) for k, v in json.loads(names_path.read_text()).items()}
        except (ValueError, AttributeError) as e:
            raise FormatError(f"names.json is not a JSON object of names ({e})", names_path) from e

    ids = sorted(cams)
    views: list[View] = []
    for vid in ids:
        if vid not in images:
            raise WorkspaceError(f"view {vid} has a cam file but no image "
                                 f"(looked for images/{vid:08d}{{{','.join(IMAGE_EXTENSIONS)}}})",
                                 cam_dir / cams[vid].name, "add the image or remove the cam file")
        cam = read_cam_file(cams[vid])
        width, height = image_size(images[vid])
        views.append(View(name=names.get(f"{vid:08d}", images[vid].name), image_path=images[vid],
                          width=width, height=height, K=cam.K, T=cam.T,
                          depth_range=cam.depth_range(default_depth_num)))
    index = {vid: i for i, vid in enumerate(ids)}
    pair_path = folder / "pair.txt"
    if pair_path.is_file():
        for ref, sources in read_pair_file(pair_path):
            if ref in index:
                views[index[ref]].sources = [(index[s], score) for s, score in sources
                                             if s in index and s != ref]
    return Scene(views=views, root=folder)


def _export_image(view: View, target: Path) -> None:
    """Copy the image when its bytes already suit the target suffix, else re-encode it."""
    same_kind = {view.image_path.suffix.lower(), target.suffix.lower()} <= {".jpg", ".jpeg"} or \
        view.image_path.suffix.lower() == target.suffix.lower()
    actual = image_size(view.image_path)
    if actual != view.size:
        raise InputError(f"image of view {view.name!r} is {actual[0]}x{actual[1]}, the scene "
                         f"says {view.width}x{view.height}", view.image_path,
                         "the scene does not describe these images: rebuild it from them")
    if same_kind and exif_orientation(view.image_path) == 1:
        with atomic_path(target) as tmp:
            shutil.copyfile(view.image_path, tmp)
    else:
        write_image(target, read_image(view.image_path))


def save_mvsnet_scene(scene: Scene, folder: str | Path, *, depth_num: int = DEFAULT_DEPTH_NUM,
                      image_ext: str = ".jpg", on_view: Callable[[], None] | None = None) -> Path:
    """Write ``scene`` as an MVSNet folder: images, cams, pair.txt and names.json.

    View i becomes id i (``images/%08d<image_ext>``, ``cams/%08d_cam.txt``). Images are copied
    when already in the target format with no EXIF rotation, else decoded (EXIF applied) and
    re-encoded. Every view needs a depth range. ``on_view()`` is called after each view is
    written (for a progress bar). Returns the folder.
    """
    folder = Path(folder)
    image_ext = image_ext if image_ext.startswith(".") else "." + image_ext
    if image_ext.lower() not in (".jpg", ".jpeg", ".png"):
        raise InputError(f"cannot export images as {image_ext!r}", folder, "use .jpg or .png")
    cams = [MvsnetCam.from_view(v, depth_num) for v in scene.views]  # fail before writing
    for i, view in enumerate(scene.views):
        _export_image(view, folder / "images" / f"{i:08d}{image_ext}")
        write_cam_file(folder / "cams" / f"{i:08d}_cam.txt", cams[i])
        if on_view is not None:
            on_view()
    write_pair_file(folder / "pair.txt", [(i, list(v.sources)) for i, v in enumerate(scene.views)])
    write_json_atomic(folder / "names.json", {f"{i:08d}": v.name for i, v in enumerate(scene.views)})
    return folder
