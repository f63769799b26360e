"""Run a function in a fresh Python process that a stopping signal kills outright.

Native libraries (pycolmap) run threads that neither Python signals nor their own cancellation
tokens stop: a cancelled call returns while its threads go on writing, and a second call on the
same files then aborts the process. In a child process, Ctrl-C, SIGTERM or SIGHUP ends them all
at once (what they wrote is left as a kill leaves it), and a native crash becomes an error
instead of taking the caller down.
"""
from __future__ import annotations

import json
import os
import pickle
import select
import shutil
import signal
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any, Callable

from .. import errors
from ..errors import STOP_SIGNALS

LOW_DISK_BYTES = 64 << 20
"""A child that dies while the disk of its log holds less than this free is reported as a full disk."""
OOM_CGROUP_ROOT = "/sys/fs/cgroup"
"""Where the cgroup file systems are mounted (the OOM-kill counters)."""
_DISK_FULL_TEXTS = ("No space left on device", "Disk quota exceeded", "database or disk is full")


def run_isolated(target: Callable[..., Any], *args: Any, on_event: Callable[..., None] | None = None,
                 stderr_file: str | Path | None = None, label: str = "the child process",
                 error: type[errors.MvsreconError] = errors.MvsreconError, **kwargs: Any) -> Any:
    """Run ``target(*args, emit=..., **kwargs)`` in a fresh Python process; return its result.

    ``target`` is a module-level function taking ``emit``; each ``emit(*event)`` in the child
    calls ``on_event(*event)`` here. Arguments are pickled; events and the result must be JSON
    values. MvsreconErrors raised in the child are re-raised here with their message, path and
    fix. The child's stdout and stderr (native logs, crash dumps) go to ``stderr_file``, kept in
    the folder the child writes to; a child that dies without a result raises ``error`` naming
    ``label``, or :class:`~mvsrecon.errors.DiskFullError` when that folder's disk is (nearly)
    full, or :class:`~mvsrecon.errors.Interrupted` when a stopping signal killed it; one killed
    by a SIGKILL not sent from here is said to have run out of memory (:func:`oom_kills`). On any
    exception here (a signal's included) the child is killed and reaped. It is started with
    ``python -m``, so scripts need no ``__main__`` guard.
    """
    log = subprocess.DEVNULL
    if stderr_file is not None:
        Path(stderr_file).parent.mkdir(parents=True, exist_ok=True)
        log = open(stderr_file, "ab")  # noqa: SIM115
    read_fd, write_fd = os.pipe()
    try:
        child = subprocess.Popen([sys.executable, "-m", __name__, "--child", str(write_fd)],
                                 stdin=subprocess.PIPE, stdout=log, stderr=log, pass_fds=(write_fd,))
    finally:
        os.close(write_fd)
        if log is not subprocess.DEVNULL:
            log.close()
    buffer, oom_before = b"", oom_kills()
    try:
        child.stdin.write(pickle.dumps((target.__module__, target.__name__, args, kwargs)))
        child.stdin.close()
        while True:
            ready, _, _ = select.select([read_fd], [], [], 0.2)
            if not ready:
                continue
            chunk = os.read(read_fd, 1 << 16)
            if not chunk:  # the child closed its end without a result: it died
                child.wait()
                if -child.returncode in STOP_SIGNALS:  # killed by a signal meant for the run
                    raise errors.Interrupted(-child.returncode)
                full = _disk_full(stderr_file, f"{label} stopped (exit code {child.returncode})")
                if full is None and child.returncode == -signal.SIGKILL:  # not ours: we kill only below
                    raise _out_of_memory(label, oom_before, stderr_file, error)
                raise full or error(
                    f"{label} stopped unexpectedly (exit code {child.returncode})", stderr_file,
                    "rerun the same command to resume; if it fails again, this file and the "
                    "log beside it say where it stopped")
            buffer += chunk
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                kind, *payload = json.loads(line)
                if kind == "event":
                    if on_event is not None:
                        on_event(*payload)
                elif kind == "result":
                    return payload[0]
                elif kind == "error":
                    name, message, path, fix = payload
                    raise getattr(errors, name, error)(message, path, fix)
                else:  # "crash": an unexpected Python exception in the child
                    said = any(text in payload[0] for text in _DISK_FULL_TEXTS)
                    full = _disk_full(stderr_file, f"{label} stopped ({payload[0].splitlines()[0]})", said)
                    raise full or RuntimeError(f"in {label}: {payload[0]}")
    finally:
        os.close(read_fd)
        if child.poll() is None:
            child.kill()
        child.wait()


def oom_kills() -> int | None:
    """How many processes the kernel's OOM killer has killed in this process's memory cgroup
    (``oom_kill`` of cgroup v2's memory.events or v1's memory.oom_control), None where no
    counter can be read."""
    try:
        lines = Path("/proc/self/cgroup").read_text().splitlines()
    except OSError:
        lines = []
    groups = {parts[1]: parts[2] for parts in (line.split(":", 2) for line in lines) if len(parts) == 3}
    root = Path(OOM_CGROUP_ROOT)
    v2, v1 = groups.get("", "/").lstrip("/"), groups.get("memory", "/").lstrip("/")
    for path in (root / v2 / "memory.events", root / "memory.events", root / "memory" / v1 / "memory.oom_control",
                 root / "memory" / "memory.oom_control"):
        try:
            for line in path.read_text().splitlines():
                key, _, value = line.partition(" ")
                if key == "oom_kill":
                    return int(value)
        except (OSError, ValueError):
            continue
    return None


def _out_of_memory(label: str, before: int | None, stderr_file: str | Path | None,
                   error: type[errors.MvsreconError]) -> errors.MvsreconError:
    """The error for a child killed by a SIGKILL that mvsrecon did not send: the OOM killer's
    when the cgroup's counter rose, else most likely its (a person's ``kill -9`` is the rest)."""
    after = oom_kills()
    if before is not None and after is not None and after > before:
        what = f"{label} ran out of memory: the kernel's OOM killer stopped it"
    else:
        what = f"{label} was killed (SIGKILL, not sent by mvsrecon), probably because the machine ran out of memory"
    return error(what, stderr_file, "free memory (close other programs) or make the job smaller: fewer --threads, "
                 "a smaller --max-image-size or fewer photos; run as it was, it will likely stop the same way")


def _disk_full(stderr_file: str | Path | None, detail: str, said: bool = False) -> errors.DiskFullError | None:
    """The error for a child that stopped while the disk of ``stderr_file`` is (nearly) full, or
    ``said`` so; None when the disk has room (and nothing said otherwise) or there is no log."""
    if stderr_file is None:
        return None
    folder = Path(stderr_file).parent
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return None
    if not said and free >= LOW_DISK_BYTES:
        return None
    return errors.DiskFullError.at(folder, f"{detail}; {free / 2**20:.1f} MB left on the disk")


def ignore_stop_signals(*_: Any) -> None:
    """Make this process (a worker whose parent stops it, such as a DataLoader worker: usable as
    ``worker_init_fn``) ignore :data:`~mvsrecon.errors.STOP_SIGNALS`. A signal sent to the whole
    process group then stops the parent alone, which ends its workers in order; a worker killed
    first would make torch's SIGCHLD handler raise in the parent's clean-up."""
    for signum in STOP_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)


def _child_main(fd: int) -> None:
    """Body of a :func:`run_isolated` child: read the job from stdin, report on pipe ``fd``."""
    import importlib  # noqa: PLC0415

    # a terminal's Ctrl-C and hang-up reach the whole process group: the parent decides; SIGTERM
    # ends the child quietly (import_pycolmap keeps glog's handler off it) and the parent reports it
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    parent = os.getppid()

    def watch_parent() -> None:  # never outlive a parent that was killed (-9) or crashed
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(3)

    threading.Thread(target=watch_parent, daemon=True).start()
    channel = os.fdopen(fd, "w", buffering=1)

    def send(*message: Any) -> None:
        channel.write(json.dumps(list(message)) + "\n")
        channel.flush()

    module, name, args, kwargs = pickle.load(sys.stdin.buffer)
    try:
        target = getattr(importlib.import_module(module), name)
        send("result", target(*args, emit=lambda *event: send("event", *event), **kwargs))
    except errors.MvsreconError as e:
        send("error", type(e).__name__, e.message, None if e.path is None else str(e.path), e.fix)
    except BaseException as e:  # noqa: BLE001 - reported to the parent
        send("crash", f"{type(e).__name__}: {e}\n{traceback.format_exc()}")


if __name__ == "__main__" and len(sys.argv) == 3 and sys.argv[1] == "--child":
    from mvsrecon.utils.isolated import _child_main as _main  # the importable copy, not this __main__ one

    _main(int(sys.argv[2]))
