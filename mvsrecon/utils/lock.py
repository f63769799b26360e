"""One mvsrecon process per output folder: ``FOLDER/.mvsrecon.lock``.

The lock is an ``fcntl.flock`` on that file, so the kernel releases it when its holder ends in
any way (``kill -9`` included); the file's text names the holder (pid, host, start time, command)
for the message a second process gets. A file left by a process that is gone is therefore not
locked and is taken over without a word. On a filesystem without ``flock`` the recorded pid
decides: a live process on this host holds the folder, a dead one's file is taken over.

A folder inside a locked folder counts as in use (``fuse OUT/dense`` while ``run OUT`` works),
except to the process that holds it. Shards of one depth stage (``infer --shard i/n``) share
their folder: each holds the folder's lock shared and its own shard's lock file exclusively
(the one that names it).
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from ..errors import InputError

LOCK_NAME = ".mvsrecon.lock"
SHARD_LOCK = ".mvsrecon.shard-{i}-of-{n}.lock"
SHARD_GLOB = ".mvsrecon.shard-*.lock"

_held: set[Path] = set()
"""The folders (resolved) this process holds."""

_NO_FLOCK = (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL)
"""What ``flock`` raises on filesystems that do not support it."""


def _holder_text() -> str:
    return json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                       "since": time.strftime("%Y-%m-%d %H:%M:%S"),
                       "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])[:300]})


def _read_holder(fd: int) -> dict:
    try:
        holder = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
        return holder if isinstance(holder, dict) else {}
    except (OSError, ValueError):
        return {}


def _alive_here(holder: dict) -> bool:
    """True when ``holder`` is a live process other than this one on this host (or on another
    host, which cannot be checked from here)."""
    pid = holder.get("pid")
    if not isinstance(pid, int) or pid == os.getpid():
        return False
    if holder.get("host") != socket.gethostname():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, owned by another user
        return True
    return True


def _in_use(folder: Path, lock: Path, holder: dict, what: str = "") -> InputError:
    pid, host = holder.get("pid", "?"), holder.get("host", "?")
    who = f"pid {pid} on {host}, since {holder.get('since', '?')}" if holder else "another process"
    command = f": {holder['command']}" if holder.get("command") else ""
    return InputError(f"{folder} is in use by mvsrecon{what} ({who}{command})", folder,
                      f"wait for it to end or stop it (kill {pid}), or choose another output folder; "
                      f"if no such process runs on {host}, delete {lock}")


def _try_flock(fd: int, flags: int) -> bool | None:
    """True: locked; False: another process holds it; None: the filesystem has no flock."""
    try:
        fcntl.flock(fd, flags | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    except OSError as e:
        if e.errno in _NO_FLOCK:
            return None
        raise


def _holder(folder: Path, fd: int) -> dict:
    """Who holds ``folder``: the text of its lock file (``fd``), or, when shards share it (they
    leave that text empty), of a shard's lock file that is held."""
    for shard in sorted(folder.glob(SHARD_GLOB)):
        try:
            shard_fd = os.open(shard, os.O_RDONLY)
        except OSError:
            continue
        try:
            if _try_flock(shard_fd, fcntl.LOCK_SH) is False:
                return _read_holder(shard_fd)
        finally:
            os.close(shard_fd)
    return _read_holder(fd)


def _refuse_if_locked(folder: Path) -> None:
    """InputError when another process holds ``folder``'s lock (a folder above the one wanted)."""
    lock = folder / LOCK_NAME
    try:
        fd = os.open(lock, os.O_RDONLY)
    except OSError:
        return
    try:
        got = _try_flock(fd, fcntl.LOCK_SH)
        if got is False or (got is None and _alive_here(_read_holder(fd))):
            raise _in_use(folder, lock, _holder(folder, fd))
    finally:
        os.close(fd)  # also releases the shared lock


def _acquire(folder: Path, name: str, flags: int, what: str = "") -> int:
    """The descriptor of ``folder/name`` flocked with ``flags`` (LOCK_EX or LOCK_SH; an exclusive
    holder writes its name into the file); InputError when another process holds it."""
    lock = folder / name
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            got = _try_flock(fd, flags)
            # without flock the recorded pid decides; shared holders cannot be told apart by it
            if got is False or (got is None and flags == fcntl.LOCK_EX and _alive_here(_read_holder(fd))):
                raise _in_use(folder, lock, _holder(folder, fd) if name == LOCK_NAME else _read_holder(fd), what)
            try:  # its last holder may have deleted the file between our open and our flock
                current = os.path.samestat(os.fstat(fd), os.stat(lock))
            except FileNotFoundError:
                current = False
            if current:
                if flags == fcntl.LOCK_EX:
                    os.ftruncate(fd, 0)
                    os.pwrite(fd, _holder_text().encode(), 0)
                return fd
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)


def _release(folder: Path, name: str, fd: int, shared: bool) -> None:
    """Delete the lock file while still holding it (so no one takes over a deleted file), unless
    other shared holders remain, and unlock."""
    if not shared or _try_flock(fd, fcntl.LOCK_EX):
        try:
            (folder / name).unlink()
        except OSError:
            pass
    os.close(fd)


@contextmanager
def folder_lock(folder: str | Path, shard: tuple[int, int] | None = None) -> Iterator[None]:
    """Hold ``folder`` (created if missing) for this process for the ``with`` block.

    InputError naming the holder when another mvsrecon process holds ``folder`` or a folder
    above it. With ``shard=(i, n)`` the folder is shared with the other shards' processes (each
    shard once at a time), not with a process that wants it whole. Released when the block ends,
    by an exception too; the lock file is deleted then.
    """
    folder = Path(folder)
    key = folder.resolve()
    if key in _held:
        yield
        return
    for parent in key.parents:
        if parent not in _held:
            _refuse_if_locked(parent)
    folder.mkdir(parents=True, exist_ok=True)
    if shard is None:
        fds = [(LOCK_NAME, _acquire(key, LOCK_NAME, fcntl.LOCK_EX), False)]
    else:
        name = SHARD_LOCK.format(i=shard[0], n=shard[1])
        fds = [(LOCK_NAME, _acquire(key, LOCK_NAME, fcntl.LOCK_SH), True)]
        try:
            fds.append((name, _acquire(key, name, fcntl.LOCK_EX, f" for shard {shard[0]}/{shard[1]}"), False))
        except BaseException:
            _release(key, *fds[0])
            raise
    _held.add(key)
    try:
        yield
    finally:
        _held.discard(key)
        for name, fd, shared in reversed(fds):
            _release(key, name, fd, shared)
