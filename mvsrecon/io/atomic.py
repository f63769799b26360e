"""Atomic file writes: write ``name.tmp-<pid>``, fsync, rename over the target.

A kill at any moment leaves either the old file, the new file, or a stray temp file
that no reader trusts, never a half-written target. A full disk removes the temp file and
raises :class:`DiskFullError` naming the folder; an exception or a signal removes it too.
"""
from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Any, Iterator

from ..errors import DISK_FULL_ERRNOS, DiskFullError, InputError


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temp path next to ``path``; on success fsync it and rename it to ``path``.

    Use for writers that take a file name (cv2.imwrite, open3d, ...). The temp name keeps
    the target's suffix so that suffix-sniffing writers pick the right format.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        if e.errno in DISK_FULL_ERRNOS:
            raise DiskFullError.at(path.parent, f"cannot create the folder ({e.strerror})") from e
        raise InputError(f"cannot create output folder: {e.strerror}", path.parent,
                         "choose a writable output folder") from e
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if e.errno in DISK_FULL_ERRNOS:
            raise DiskFullError.at(path.parent, f"cannot write {path.name} ({e.strerror})") from e
        raise InputError(f"cannot write file: {e.strerror or e}", path,
                         "check free disk space and write permission of the output folder") from e
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
    return path


def write_text_atomic(path: str | Path, text: str) -> Path:
    return write_bytes_atomic(path, text.encode())


def write_json_atomic(path: str | Path, obj: Any) -> Path:
    return write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")
