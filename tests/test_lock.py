"""One mvsrecon process per output folder: the lock file, its message, stale locks, shards."""
from __future__ import annotations

import errno
import json
import os
import signal
import socket
import subprocess
import sys

import pytest

from mvsrecon.errors import InputError
from mvsrecon.utils import lock as lock_mod
from mvsrecon.utils.lock import LOCK_NAME, folder_lock

HOLD = """
import sys
from mvsrecon.utils.lock import folder_lock
shard = tuple(map(int, sys.argv[2].split("/"))) if len(sys.argv) > 2 else None
with folder_lock(sys.argv[1], shard):
    print("held", flush=True)
    sys.stdin.read()
"""


@pytest.fixture
def holder():
    """Start a process holding a folder's lock; ends every process it started."""
    procs = []

    def start(folder, shard=None):
        args = [sys.executable, "-c", HOLD, str(folder)] + ([shard] if shard else [])
        p = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        procs.append(p)
        assert p.stdout.readline().strip() == "held"
        return p

    yield start
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait()


def dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_second_process_is_refused_with_the_holders_pid_and_host(tmp_path, holder):
    out = tmp_path / "out"
    p = holder(out)
    with pytest.raises(InputError) as e:
        with folder_lock(out):
            pass
    text = str(e.value)
    assert f"{out} is in use by mvsrecon (pid {p.pid} on {socket.gethostname()}, since " in text
    assert f"kill {p.pid}" in e.value.fix and str(out / LOCK_NAME) in e.value.fix
    p.stdin.close()  # the holder ends: the folder is free again, its lock file gone
    p.wait()
    assert not (out / LOCK_NAME).exists()
    with folder_lock(out):
        assert json.loads((out / LOCK_NAME).read_text())["pid"] == os.getpid()
    assert not (out / LOCK_NAME).exists()


def test_a_lock_left_by_a_killed_process_is_taken_over(tmp_path, holder):
    out = tmp_path / "out"
    p = holder(out)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert json.loads((out / LOCK_NAME).read_text())["pid"] == p.pid  # the file stays, unlocked
    with folder_lock(out):
        assert json.loads((out / LOCK_NAME).read_text())["pid"] == os.getpid()


def test_a_stale_file_naming_a_dead_pid_is_taken_over(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / LOCK_NAME).write_text(json.dumps({"pid": dead_pid(), "host": socket.gethostname(), "since": "x"}))
    with folder_lock(out):
        assert json.loads((out / LOCK_NAME).read_text())["pid"] == os.getpid()


def test_released_when_the_block_raises(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        with folder_lock(out):
            raise KeyboardInterrupt
    assert not (out / LOCK_NAME).exists()
    r = subprocess.run([sys.executable, "-c", HOLD, str(out)], input="", capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "held"


def test_a_folder_inside_a_held_folder_is_in_use_except_to_its_holder(tmp_path):
    out = tmp_path / "out"
    with folder_lock(out):
        with folder_lock(out / "dense"):  # run holds OUT and calls infer on OUT/dense
            assert (out / "dense" / LOCK_NAME).is_file()
        r = subprocess.run([sys.executable, "-c", HOLD, str(out / "dense")], input="", capture_output=True,
                           text=True)
        assert r.returncode != 0 and f"{out} is in use by mvsrecon (pid {os.getpid()}" in r.stderr
    assert not (out / "dense").joinpath(LOCK_NAME).exists() and not (out / LOCK_NAME).exists()


def test_shards_share_a_folder_that_a_whole_run_cannot_take(tmp_path, holder):
    out = tmp_path / "out"
    first = holder(out, "0/2")
    with folder_lock(out, (1, 2)):  # the other shard: allowed
        pass
    with pytest.raises(InputError, match="for shard 0/2"):
        with folder_lock(out, (0, 2)):  # the same shard twice: refused
            pass
    with pytest.raises(InputError, match=f"pid {first.pid}"):
        with folder_lock(out):  # the whole folder: refused while a shard works
            pass
    first.stdin.close()
    first.wait()
    with folder_lock(out):
        pass
    assert sorted(p.name for p in out.iterdir()) == []


def test_without_flock_the_recorded_pid_decides(tmp_path, monkeypatch):
    def no_flock(fd, flags):
        raise OSError(errno.ENOLCK, "no locks available")

    monkeypatch.setattr(lock_mod.fcntl, "flock", no_flock)
    live = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE)
    try:
        out = tmp_path / "out"
        out.mkdir()
        (out / LOCK_NAME).write_text(json.dumps({"pid": live.pid, "host": socket.gethostname(), "since": "x"}))
        with pytest.raises(InputError, match=f"pid {live.pid}"):
            with folder_lock(out):
                pass
    finally:
        live.kill()
        live.wait()
    (out / LOCK_NAME).write_text(json.dumps({"pid": dead_pid(), "host": socket.gethostname(), "since": "x"}))
    with folder_lock(out):
        assert json.loads((out / LOCK_NAME).read_text())["pid"] == os.getpid()


def test_a_second_cli_run_on_a_folder_in_use_exits_2_naming_the_holder(tmp_path):
    from PIL import Image

    images, out = tmp_path / "images", tmp_path / "out"
    images.mkdir()
    for i in range(2):
        Image.new("RGB", (64, 48), (i, i, i)).save(images / f"{i}.png")
    with folder_lock(out):
        r = subprocess.run([sys.executable, "-m", "cli.main", "run", str(images), str(out)],
                           capture_output=True, text=True, env={**os.environ, "COLUMNS": "500"})
        before = sorted(p.name for p in out.iterdir())
    assert r.returncode == 2, r.stderr
    assert "is in use by mvsrecon" in r.stderr and f"pid {os.getpid()}" in r.stderr and "Traceback" not in r.stderr
    assert before == [LOCK_NAME]  # the refused run wrote nothing
