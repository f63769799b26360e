"""Exit codes (README, *Exit codes*): 0 success, 2 what the user can fix, 1 a bug, 128 + n a signal."""
from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cli import app as app_mod
from cli.main import main
from mvsrecon.errors import DiskFullError, Interrupted

ROOT = Path(__file__).resolve().parents[1]
RESUME = "interrupted (rerun the same command to resume)"


@pytest.fixture
def command():
    """Register a hidden command ``probe`` whose body is the function given; removed afterwards."""
    def register(body):
        app_mod.app.command("probe", hidden=True)(body)

    yield register
    app_mod.app.registered_commands = [c for c in app_mod.app.registered_commands if c.name != "probe"]


def exit_code(args: list[str]) -> int:
    with pytest.raises(SystemExit) as e:
        main(args)
    return e.value.code


@pytest.mark.parametrize("args, said", [
    (["infer", "x", "--bogus"], "--bogus"),
    (["infer", "x", "--num-src", "abc"], "'abc'"),
    (["infer"], "Missing argument 'WORKSPACE'"),
    (["sfm", "photos"], "Missing argument 'OUT'"),
])
def test_usage_errors_exit_2_with_the_usage_line_and_try_help(args, said, capsys):
    assert exit_code(args) == 2
    err = capsys.readouterr().err
    assert f"Usage: mvsrecon {args[0]} [OPTIONS]" in err and f"Try 'mvsrecon {args[0]} --help' for help." in err
    assert said in err and "unexpected error" not in err and "Traceback" not in err


def test_help_and_version_exit_0(capsys):
    main(["--version"])
    main(["infer", "--help"])
    assert "mvsrecon 0." in capsys.readouterr().out


def test_a_missing_images_folder_exits_2_in_red_naming_the_path(tmp_path):
    missing = tmp_path / "no_such_photos"
    env = {**os.environ, "FORCE_COLOR": "1", "COLUMNS": "300"}
    r = subprocess.run([sys.executable, "-m", "cli.main", "sfm", str(missing), str(tmp_path / "out")],
                       capture_output=True, text=True, env=env, cwd=ROOT)
    assert r.returncode == 2, r.stderr
    assert "\x1b[" in r.stderr and "31" in r.stderr  # ANSI red
    assert "image folder not found" in r.stderr and str(missing) in r.stderr and "fix:" in r.stderr
    assert not (tmp_path / "out").exists()


def test_a_bug_is_one_line_and_its_traceback_comes_with_debug(command, capsys):
    def probe():
        raise ValueError("kaboom\nsecond line of the message")

    command(probe)
    assert exit_code(["probe"]) == 1
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1, lines
    assert "unexpected error: ValueError: kaboom" in lines[0] and "please report it" in lines[0]
    assert "--debug" in lines[0]
    assert exit_code(["--debug", "probe"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "second line of the message" in err and "please report it" in err


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_a_stopping_signal_exits_128_plus_its_number(command, capsys, signum, code):
    def probe():
        os.kill(os.getpid(), signum)
        time.sleep(10)  # the handler interrupts this
        raise AssertionError("not interrupted")

    before = signal.getsignal(signum)
    command(probe)
    start = time.monotonic()
    assert exit_code(["probe"]) == code
    assert time.monotonic() - start < 5
    err = capsys.readouterr().err
    assert RESUME in err and "Traceback" not in err and "unexpected" not in err
    assert signal.getsignal(signum) is before  # main() puts the handlers back


def test_a_child_stopped_by_a_signal_exits_like_the_signal(command, capsys):
    def probe():
        raise Interrupted(signal.SIGTERM)  # what run_isolated raises when a signal killed its child

    command(probe)
    assert exit_code(["probe"]) == 143
    assert RESUME in capsys.readouterr().err


def test_a_full_disk_anywhere_exits_2_naming_the_folder(command, capsys, tmp_path):
    target = tmp_path / "out" / "depth" / "0001.pfm"

    def probe():
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(target))

    command(probe)
    assert exit_code(["probe"]) == 2
    err = capsys.readouterr().err
    assert "the disk is full" in err and str(target.parent) in err and "free space" in err
    assert "unexpected" not in err


def test_an_atomic_write_on_a_full_disk_leaves_the_old_file_and_no_temp_file(tmp_path, monkeypatch):
    from mvsrecon.io import atomic

    target = tmp_path / "views" / "0001.json"
    atomic.write_text_atomic(target, "old\n")

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(atomic.os, "fsync", full)
    with pytest.raises(DiskFullError) as e:
        atomic.write_text_atomic(target, "new\n")
    assert e.value.path == target.parent and "0001.json" in e.value.message and "rerun" in e.value.fix
    assert target.read_text() == "old\n" and sorted(p.name for p in target.parent.iterdir()) == ["0001.json"]


def _can_mount_tmpfs() -> bool:
    if shutil.which("unshare") is None:
        return False
    r = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=1m tmpfs /mnt"], capture_output=True)
    return r.returncode == 0


@pytest.mark.skipif(not _can_mount_tmpfs(), reason="needs unshare -m and tmpfs mounts (root)")
def test_sfm_on_a_full_disk_names_the_folder_and_leaves_an_unfinished_marker(tmp_path):
    """pycolmap dies (SIGABRT, an empty log) when its database does not fit: a 1 MB disk of its own
    (a tmpfs in a private mount namespace, gone with the command)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    images = ROOT / "sample_scenes" / "objects" / "images"
    script = (f'mount -t tmpfs -o size=1m tmpfs "{disk}" && cd "{ROOT}" && '
              f'{sys.executable} -m cli.main sfm "{images}" "{disk}/out" --threads 1; rc=$?; '
              f'cat "{disk}/out/stage.json"; exit $rc')
    env = {**os.environ, "COLUMNS": "300"}
    r = subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, env=env)
    assert r.returncode == 2, r.stderr
    assert "the disk is full" in r.stderr and f"{disk}/out" in r.stderr and "unexpected" not in r.stderr
    assert '"complete": false' in r.stdout  # a rerun resumes; nothing is taken as finished


@pytest.mark.parametrize("args, flag", [
    (["sfm", str(ROOT / "sample_scenes" / "objects" / "images"), "out", "--max-num-features", "0"],
     "--max-num-features"),
    (["prepare", str(ROOT / "sample_scenes" / "objects"), "OUT", "--num-src", "0"], "--num-src"),
])
def test_a_bad_option_value_names_the_flag_not_the_field(args, flag, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert exit_code(args) == 2
    err = capsys.readouterr().err
    assert f"{flag} must be in 1 .. " in err and ", got 0" in err and flag[2:].replace("-", "_") not in err
    assert not (tmp_path / "out").exists() and not (tmp_path / "OUT").exists()
