"""One error family for everything a user can cause, and the exception a stopping signal raises.

Each error says what went wrong, on which path, and how to fix it. The CLI prints
``str(err)`` in red and exits with status 2.
"""
from __future__ import annotations

import errno
import signal
from pathlib import Path

DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
"""``OSError.errno`` values that mean the disk (or the user's quota) is full."""
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""The signals that stop a run cleanly (:class:`Interrupted`): Ctrl-C; ``kill``, a batch scheduler's
time limit or a container stop; a closed terminal."""


class MvsreconError(Exception):
    """Base class: ``message`` (what went wrong), ``path`` (where) and ``fix`` (what to do)."""

    def __init__(self, message: str, path: str | Path | None = None, fix: str | None = None):
        self.message = message
        self.path = None if path is None else Path(path)
        self.fix = fix
        super().__init__(self.__str__())

    def __str__(self) -> str:
        text = self.message
        if self.path is not None:
            text += f"\n  path: {self.path}"
        if self.fix:
            text += f"\n  fix: {self.fix}"
        return text


class InputError(MvsreconError):
    """A missing path, an empty folder, a bad option value."""


class ImageReadError(MvsreconError):
    """An image that cannot be decoded (corrupt, truncated, not an image)."""


class FormatError(MvsreconError):
    """A file whose content does not follow its format (cams.txt, depth .bin, PFM, PLY, ...)."""


class WorkspaceError(MvsreconError):
    """A workspace folder that is none of the layouts we accept, or is incomplete."""


class SfMError(MvsreconError):
    """Structure from motion failed (too few registered images, no model)."""


class WeightsError(MvsreconError):
    """Missing, corrupt or mismatched network weights."""


class StageConfigError(MvsreconError):
    """A stage folder was made with a different config; pass --overwrite to redo it."""


class DependencyError(MvsreconError):
    """An optional system library or package is missing."""


class EstimationError(MvsreconError):
    """Depth estimation cannot run on the given views (bad range, no overlap, size mismatch)."""


class DiskFullError(MvsreconError):
    """The disk (or the user's quota) that holds an output folder is full."""

    @classmethod
    def at(cls, folder: str | Path | None, detail: str = "no space left on the device") -> "DiskFullError":
        """The error for a full disk under ``folder``; ``detail`` says what stopped (strerror, a log)."""
        return cls(f"the disk is full: {detail}", folder,
                   "free space on that disk (or choose an output folder on another disk), "
                   "then rerun the same command to resume")


class Interrupted(KeyboardInterrupt):
    """A stopping signal (SIGINT, SIGTERM, SIGHUP) arrived; ``signum`` says which.

    A KeyboardInterrupt, so that everything that cleans up after Ctrl-C (temp files, child
    processes) cleans up after ``kill`` and a closed terminal too; the CLI exits ``128 + signum``.
    """

    def __init__(self, signum: int):
        self.signum = int(signum)
        super().__init__(signal.Signals(self.signum).name)
