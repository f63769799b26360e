"""SIGTERM, SIGHUP and SIGINT stop every command cleanly: the resume note, exit 128 + n, no native
stack dump, the SfM child ended, and a rerun finishes what was left."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cli.main import main
from mvsrecon.errors import DiskFullError, Interrupted, SfMError
from mvsrecon.stage import read_marker
from mvsrecon.synthetic import SyntheticConfig, run_synthetic
from mvsrecon.utils.isolated import run_isolated

ROOT = Path(__file__).resolve().parents[1]
RESUME = "interrupted (rerun the same command to resume)"


def start(args: list[str], log: Path) -> subprocess.Popen:
    """``python -m cli.main ARGS`` in a session of its own (a process group to signal), stderr to ``log``."""
    with open(log, "wb") as f:
        return subprocess.Popen([sys.executable, "-m", "cli.main", *args], stdout=subprocess.DEVNULL, stderr=f,
                                cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"}, start_new_session=True)


def wait_for(proc: subprocess.Popen, ready, what: str, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while not ready():
        assert proc.poll() is None, f"the command ended before {what}"
        assert time.monotonic() < deadline, f"no {what} after {timeout} s"
        time.sleep(0.02)


def children(pid: int) -> list[int]:
    """Processes whose parent is ``pid``."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def assert_clean_stop(text: str) -> None:
    assert RESUME in text, text
    for native in ("stack trace", "Aborted", "Traceback", "unexpected error"):
        assert native not in text, text


# ----------------------------------------------------------------------------- infer


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("signals") / "scene"
    run_synthetic(SyntheticConfig(seed=2, views=6, width=320, height=240), out)
    return out


def infer_args(scene: Path, out: Path) -> list[str]:
    return ["infer", str(scene), "--out", str(out), "--num-src", "3", "--estimator", "planesweep", "--threads", "1"]


def records(out: Path) -> list[Path]:
    """The views' records (written last, atomically: a view is done when it has one), not temp files."""
    return [p for p in (out / "views").glob("*.json") if not p.name.startswith(".")]


def maps(out: Path) -> dict[str, bytes]:
    return {f"{sub}/{p.name}": p.read_bytes() for sub in ("depth", "confidence", "normal")
            for p in sorted((out / sub).iterdir())}


def test_sigterm_mid_depth_stage_then_rerun_equals_an_uninterrupted_run(scene, tmp_path):
    ref, out = tmp_path / "ref", tmp_path / "out"
    main(infer_args(scene, ref))  # uninterrupted, in this process (also compiles the kernels, once)
    proc = start(infer_args(scene, out), tmp_path / "stderr.txt")
    wait_for(proc, lambda: records(out), "finished view")
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 143
    stopped = time.monotonic() - t0  # the view in progress is dropped, not waited for (issue 26: 25 s once)
    assert_clean_stop((tmp_path / "stderr.txt").read_text())
    assert "Exception ignored" not in (tmp_path / "stderr.txt").read_text()
    assert stopped < 5, stopped
    assert read_marker(out) is None and 0 < len(records(out)) < 6  # stopped mid-stage
    assert not list(out.rglob(".tmp-*"))  # the view it was writing left no temp file
    main(infer_args(scene, out))
    assert read_marker(out)["complete"]
    assert maps(out) == maps(ref)  # byte for byte


# ----------------------------------------------------------------------------- sfm (a child process)


@pytest.fixture(scope="module")
def photos(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("signals") / "photos"
    run_synthetic(SyntheticConfig(seed=0, views=10, width=320, height=240), out)
    return out / "images"


def sfm_args(photos: Path, out: Path) -> list[str]:
    return ["sfm", str(photos), str(out), "--threads", "1", "--no-prepare"]


def start_sfm_until_the_child_works(photos: Path, out: Path, log: Path) -> tuple[subprocess.Popen, int]:
    """Start `sfm`; return once its pycolmap child has imported pycolmap and opened the database."""
    proc = start(sfm_args(photos, out), log)
    wait_for(proc, lambda: (out / "database.db").exists() and children(proc.pid), "pycolmap child")
    return proc, children(proc.pid)[0]


def test_sigterm_mid_sfm_ends_the_child_and_a_rerun_completes(photos, tmp_path):
    out = tmp_path / "out"
    proc, child = start_sfm_until_the_child_works(photos, out, tmp_path / "stderr.txt")
    proc.send_signal(signal.SIGTERM)  # `kill PID`: the command alone; it ends its child
    assert proc.wait(timeout=60) == 143
    assert not alive(child)
    assert_clean_stop((tmp_path / "stderr.txt").read_text())
    assert read_marker(out)["complete"] is False
    main(sfm_args(photos, out))
    marker = read_marker(out)
    assert marker["complete"] and marker["summary"]["registered"] > 0


@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_a_signal_to_the_process_group_mid_sfm(photos, tmp_path, signum, code):
    """A container stop or a batch scheduler (SIGTERM) and a closed terminal (SIGHUP) signal the
    child too: it must not dump a stack (glog's handler) and must not outlive the command."""
    out = tmp_path / "out"
    proc, child = start_sfm_until_the_child_works(photos, out, tmp_path / "stderr.txt")
    os.killpg(proc.pid, signum)
    assert proc.wait(timeout=60) == code
    assert not alive(child)
    assert_clean_stop((tmp_path / "stderr.txt").read_text())
    assert "stack trace" not in (out / "logs" / "pycolmap.stderr").read_text()
    assert read_marker(out)["complete"] is False


# ----------------------------------------------------------------------------- train (DataLoader workers)


def test_sigterm_to_the_process_group_mid_training_with_workers(tmp_path):
    """Workers ignore the signal and are ended by the trainer: none is killed first, which would
    make torch's SIGCHLD handler raise in the clean-up ("DataLoader worker ... is killed")."""
    scene, run = tmp_path / "scene", tmp_path / "run"
    run_synthetic(SyntheticConfig(seed=1, views=4, width=128, height=96), scene)
    proc = start(["train", "synthetic", "max_steps=500", "checkpoint_every=1", "scales.batch_size=1",
                  'scales.sub_batch={"64": 1}', "--data", str(scene), "--out", str(run), "--device", "cpu",
                  "--threads", "1", "--workers", "2", "--no-progress"], tmp_path / "stderr.txt")
    wait_for(proc, lambda: (run / "checkpoints" / "last.pt").exists() and len(children(proc.pid)) >= 2,
             "first checkpoint")
    workers = children(proc.pid)
    os.killpg(proc.pid, signal.SIGTERM)
    assert proc.wait(timeout=60) == 143
    text = (tmp_path / "stderr.txt").read_text()
    assert "interrupted (continue with `mvsrecon train --out RUN --resume`)" in text, text
    assert "Traceback" not in text and "Exception ignored" not in text and "killed by signal" not in text, text
    assert not any(alive(pid) for pid in workers)


# ----------------------------------------------------------------------------- the parts


def test_importing_pycolmap_leaves_sigterm_to_python():
    """pycolmap's import installs glog's failure handler, which takes SIGTERM and prints a stack."""
    code = ("import os, signal\n"
            "from mvsrecon.utils.lazy import import_pycolmap\n"
            "signal.signal(signal.SIGTERM, lambda n, f: os._exit(7))\n"
            "import_pycolmap()\n"
            "os.kill(os.getpid(), signal.SIGTERM)\n"
            "signal.pause()\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 7 and "stack trace" not in r.stderr, r.stderr


def report_pid_and_wait(*, emit) -> None:
    """A run_isolated job: tell the parent our pid, then wait to be killed."""
    emit(os.getpid())
    time.sleep(60)


def die(*, emit) -> None:
    """A run_isolated job that dies without a result, as a native crash does."""
    os.kill(os.getpid(), signal.SIGKILL)


@pytest.fixture
def child_imports_tests(monkeypatch):
    """run_isolated's child imports jobs by module name: let it find this test module."""
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")]))


def test_a_child_stopped_by_sigterm_raises_interrupted(child_imports_tests, tmp_path):
    with pytest.raises(Interrupted) as e:
        run_isolated(report_pid_and_wait, on_event=lambda pid: os.kill(pid, signal.SIGTERM),
                     stderr_file=tmp_path / "child.log")
    assert e.value.signum == signal.SIGTERM


def test_a_child_that_dies_on_a_full_disk_names_the_disk(child_imports_tests, tmp_path, monkeypatch):
    with pytest.raises(SfMError, match="killed .SIGKILL, not sent by mvsrecon., probably because the machine "
                                       "ran out of memory"):
        run_isolated(die, stderr_file=tmp_path / "child.log", label="pycolmap", error=SfMError)
    import shutil
    from types import SimpleNamespace

    monkeypatch.setattr(shutil, "disk_usage", lambda path: SimpleNamespace(total=10 << 30, used=10 << 30, free=1 << 20))
    with pytest.raises(DiskFullError, match=r"pycolmap stopped \(exit code -9\); 1.0 MB left") as e:
        run_isolated(die, stderr_file=tmp_path / "child.log", label="pycolmap", error=SfMError)
    assert e.value.path == tmp_path


def count_an_oom_kill_and_die(events: str, *, emit) -> None:
    """A run_isolated job killed the way the kernel's OOM killer kills: the cgroup counts it, then SIGKILL."""
    Path(events).write_text("oom 1\noom_kill 1\n")
    os.kill(os.getpid(), signal.SIGKILL)


def test_a_child_the_oom_killer_stopped_is_said_to_have_run_out_of_memory(child_imports_tests, tmp_path,
                                                                          monkeypatch):
    """Not "rerun to resume" (which runs out of memory again): what ran out and what to lower."""
    from mvsrecon.utils import isolated

    events = tmp_path / "cgroup" / "memory.events"
    events.parent.mkdir()
    events.write_text("oom 0\noom_kill 0\n")
    monkeypatch.setattr(isolated, "OOM_CGROUP_ROOT", str(events.parent))
    assert isolated.oom_kills() == 0
    with pytest.raises(SfMError) as e:
        run_isolated(count_an_oom_kill_and_die, str(events), stderr_file=tmp_path / "child.log", label="pycolmap",
                     error=SfMError)
    assert e.value.message == "pycolmap ran out of memory: the kernel's OOM killer stopped it"
    assert "--threads" in e.value.fix and "rerun" not in e.value.fix
