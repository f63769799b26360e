"""COLMAP sparse models (``cameras``, ``images``, ``points3D``, ``rigs``, ``frames``; .bin or .txt).

Reading and writing go through ``pycolmap.Reconstruction``. Binary files are walked once in
Python before pycolmap sees them, because pycolmap loops forever on some truncated or garbage
binary files (e.g. a name that runs into the end of ``images.bin``); the walk turns those into
a FormatError naming the file.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import struct
from pathlib import Path


from ..errors import FormatError, InputError, WorkspaceError
from ..utils.lazy import import_pycolmap

MODEL_FILES = ("cameras", "images", "points3D")
"""The files every COLMAP model has; ``rigs`` and ``frames`` exist since COLMAP 3.12."""
_ALL_FILES = ("cameras", "images", "points3D", "rigs", "frames")
PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")


# --------------------------------------------------------------------------- reading

def model_format(path: str | Path) -> str | None:
    """``"bin"`` or ``"txt"`` when ``path`` holds a complete COLMAP model, else None."""
    path = Path(path)
    for ext in ("bin", "txt"):
        if all((path / f"{name}.{ext}").is_file() for name in MODEL_FILES):
            return ext
    return None


class _Walker:
    """Bounds-checked reads over a binary model file."""

    def __init__(self, data: bytes, path: Path):
        self.data, self.path, self.pos = data, path, 0

    def take(self, fmt: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise FormatError(f"COLMAP model file is truncated (ends at byte {len(self.data)} while "
                              f"reading byte {self.pos + size})", self.path,
                              "the model is corrupt: re-run SfM or copy the model again")
        values = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return values

    def skip(self, nbytes: int) -> None:
        if nbytes < 0 or self.pos + nbytes > len(self.data):
            raise FormatError("COLMAP model file is truncated or corrupt (a count runs past the "
                              "end of the file)", self.path,
                              "the model is corrupt: re-run SfM or copy the model again")
        self.pos += nbytes

    def count(self, min_record: int) -> int:
        (n,) = self.take("<Q")
        if n * min_record > len(self.data) - self.pos:
            raise FormatError(f"COLMAP model file announces {n} records, more than its "
                              f"{len(self.data)} bytes can hold (truncated or corrupt)",
                              self.path, "the model is corrupt: re-run SfM or copy the model again")
        return n

    def done(self) -> None:
        if self.pos != len(self.data):
            raise FormatError(f"COLMAP model file has {len(self.data) - self.pos} unexpected bytes "
                              "after its records", self.path,
                              "the model is corrupt or from an unsupported COLMAP version")


def _camera_param_counts() -> dict[int, int]:
    pycolmap = import_pycolmap()
    counts = {}
    for name, model in pycolmap.CameraModelId.__members__.items():
        if name != "INVALID":
            counts[int(model.value)] = len(pycolmap.Camera.create_from_model_id(0, model, 1.0, 1, 1).params)
    return counts


def _walk_binary_model(folder: Path) -> None:
    """Check that every binary model file holds exactly the records its counts announce."""
    params = _camera_param_counts()
    for name in _ALL_FILES:
        path = folder / f"{name}.bin"
        if not path.is_file():
            continue
        w = _Walker(path.read_bytes(), path)
        if name == "cameras":
            for _ in range(w.count(24)):
                _, model_id, _, _ = w.take("<iiQQ")
                if model_id not in params:
                    raise FormatError(f"unknown COLMAP camera model id {model_id}", path)
                w.skip(8 * params[model_id])
        elif name == "images":
            for _ in range(w.count(73)):
                w.skip(4 + 56 + 4)  # image id, quaternion + translation, camera id
                end = w.data.find(b"\0", w.pos)
                if end < 0:
                    w.skip(len(w.data) + 1)  # raises: the name runs into the end of the file
                w.pos = end + 1
                (n,) = w.take("<Q")
                w.skip(24 * n)  # x, y, point3D id
        elif name == "points3D":
            for _ in range(w.count(51)):
                w.skip(8 + 24 + 3 + 8)  # id, xyz, rgb, error
                (n,) = w.take("<Q")
                w.skip(8 * n)  # image id, point2D index
        elif name == "rigs":
            for _ in range(w.count(8)):
                _, n = w.take("<II")
                if n > 0:
                    w.skip(8)  # reference sensor (type, id)
                for _ in range(max(n - 1, 0)):
                    _, _, has_pose = w.take("<iIB")
                    if has_pose:
                        w.skip(56)
        elif name == "frames":
            for _ in range(w.count(68)):
                w.skip(4 + 4 + 56)  # frame id, rig id, rig_from_world
                (n,) = w.take("<I")
                w.skip(16 * n)  # sensor type, sensor id, data id
        w.done()


def read_colmap_model(path: str | Path):
    """Read a COLMAP sparse model folder (binary preferred, else text) -> pycolmap.Reconstruction.

    Raises WorkspaceError when the folder or its model files are missing, FormatError when
    their content is corrupt.
    """
    path = Path(path)
    if not path.is_dir():
        raise WorkspaceError("COLMAP model folder not found", path,
                             "pass the folder that holds cameras.bin, images.bin, points3D.bin "
                             "(e.g. sparse/0)")
    fmt = model_format(path)
    if fmt is None:
        present = sorted(p.name for p in path.iterdir() if p.stem in _ALL_FILES)
        nested = [p for p in sorted(path.iterdir()) if p.is_dir() and model_format(p)]
        fix = (f"the model seems to be in {nested[0]}: pass that folder" if nested else
               "pass the folder that holds cameras, images and points3D (.bin or .txt)")
        what = f"found only {', '.join(present)}" if present else "no model files"
        raise WorkspaceError(f"not a complete COLMAP model ({what})", path, fix)
    if fmt == "bin":
        _walk_binary_model(path)
    pycolmap = import_pycolmap()
    rec = pycolmap.Reconstruction()
    try:
        (rec.read_binary if fmt == "bin" else rec.read_text)(str(path))
    except (ValueError, RuntimeError, IndexError, KeyError, OverflowError) as e:
        raise FormatError(f"cannot read COLMAP model ({fmt}): {str(e).strip()[:300]}", path,
                          "the model files are corrupt or inconsistent: re-run SfM") from e
    return rec


def write_reconstruction(rec, path: str | Path, binary: bool = True) -> Path:
    """Write a pycolmap.Reconstruction as a COLMAP sparse model folder (binary or text); returns the folder.

    The model is written to a temporary folder and its files moved into ``path``; model files
    of the other format already in ``path`` are removed so that readers see this model.
    """
    path = Path(path)
    tmp = path.parent / f".tmp-{os.getpid()}-{path.name}"
    try:
        path.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        (rec.write_binary if binary else rec.write_text)(str(tmp))
        ext, other = ("bin", "txt") if binary else ("txt", "bin")
        for name in _ALL_FILES:
            with contextlib.suppress(FileNotFoundError):
                (path / f"{name}.{other}").unlink()
            src = tmp / f"{name}.{ext}"
            if src.is_file():
                with open(src, "rb+") as f:
                    os.fsync(f.fileno())
                os.replace(src, path / src.name)
    except (OSError, ValueError, RuntimeError) as e:
        raise InputError(f"cannot write COLMAP model: {e}", path,
                         "check free disk space and write permission of the output folder") from e
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path
