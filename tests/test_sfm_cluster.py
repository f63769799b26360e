"""SfM on the loopback two-node Ray cluster (``sfm --executor ray``): the same database rows and
model as a local run, also with a worker SIGKILLed mid-extraction; a driver SIGKILLed during the
extraction resumes without extracting again what the database holds. And the local run itself
gives the same database and model under a competing CPU load (RANSAC seeded per pair, not per
thread), which is what makes the cluster's results comparable at all."""
from __future__ import annotations

import importlib.util
import multiprocessing
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from mvsrecon.errors import DependencyError, InputError
from mvsrecon.sfm import SfMConfig, run_sfm
from mvsrecon.sfm.config import hashed_config
from mvsrecon.stage import read_marker
from mvsrecon.synthetic import SyntheticConfig, run_synthetic
from ray_cluster import loopback_cluster, worker_processes
from test_reproducible import data_digests, database_rows

needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed")

VIEWS = 8
PAIRS = VIEWS * (VIEWS - 1) // 2


def _burn(stop) -> None:
    while not stop.is_set():
        pass


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    out = tmp_path_factory.mktemp("syn") / "scene"
    run_synthetic(SyntheticConfig(seed=4711, views=VIEWS, width=320, height=240), out)
    return out / "images"


@pytest.fixture(scope="module")
def local_run(photos, tmp_path_factory):
    """A local run on one thread, on an otherwise idle process."""
    out = tmp_path_factory.mktemp("local") / "out"
    summary = run_sfm(SfMConfig(threads=1), photos, out)
    assert summary.registered == VIEWS and summary.extracted == VIEWS and summary.matched_pairs == PAIRS
    return out


def model_digests(out: Path) -> dict[str, str]:
    return {k: v for k, v in data_digests(out).items() if k.startswith(("sparse/", "dense/sparse/"))}


def assert_same_sfm(a: Path, b: Path) -> None:
    """The same database rows (features, matches, two-view geometries, ids) and model files."""
    rows_a, rows_b = database_rows(a / "database.db"), database_rows(b / "database.db")
    assert rows_a["keypoints"] and rows_a["two_view_geometries"]
    assert {t: rows_a[t] == rows_b[t] for t in rows_a} == {t: True for t in rows_a}
    digests = model_digests(a)
    assert "sparse/images.bin" in digests and digests == model_digests(b)


def test_a_local_run_under_a_competing_load_gives_the_same_database_and_model(photos, local_run, tmp_path):
    """Issue 26 item 6: matching threads that carried RANSAC state across pairs would make the
    verified geometries depend on which thread got which pair. Two threads here, while two other
    processes keep both cores busy, against one thread on an idle machine."""
    stop = multiprocessing.Event()
    burners = [multiprocessing.Process(target=_burn, args=(stop,)) for _ in range(2)]
    for p in burners:
        p.start()
    try:
        run_sfm(SfMConfig(threads=2), photos, tmp_path / "loaded")
    finally:
        stop.set()
        for p in burners:
            p.join()
    assert_same_sfm(local_run, tmp_path / "loaded")


@pytest.fixture(scope="module")
def cluster():
    with loopback_cluster() as found:
        yield found


def sfm_cli(photos, out, address, env, command=("sfm", "--no-prepare")):
    cmd = [sys.executable, "-m", "cli.main", command[0], str(photos), str(out), *command[1:], "--executor", "ray",
           "--ray-address", address]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@needs_ray
def test_sfm_on_the_cluster_equals_a_local_run(photos, local_run, cluster, tmp_path):
    address, env, _ = cluster
    out = tmp_path / "elsewhere" / "out"  # a folder no node is told about: only the driver writes it
    proc = sfm_cli(photos, out, address, env, command=("run", "--until", "sfm"))  # run's flags reach SfM
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stdout[-3000:] + stderr[-3000:]
    assert_same_sfm(local_run, out)
    summary = read_marker(out)["summary"]
    assert summary["extracted"] == VIEWS and summary["matched_pairs"] == PAIRS
    workers = summary["workers"]
    assert sum(w.get("photos", 0) for w in workers.values()) == VIEWS
    assert sum(w.get("pairs", 0) for w in workers.values()) == PAIRS
    assert len(workers) >= 2  # one task per CPU: a node's CPU each


@needs_ray
def test_sequential_matching_on_the_cluster_equals_a_local_run(photos, cluster, tmp_path):
    """The sequential matcher's pairs (each frame with its next two) matched on the workers give
    the database and model of a local sequential run."""
    address, env, _ = cluster
    local = run_sfm(SfMConfig(matcher="sequential", sequential_overlap=2, threads=1), photos, tmp_path / "local")
    assert local.matcher == "sequential" and local.planned_pairs == (VIEWS - 1) + (VIEWS - 2)
    proc = sfm_cli(photos, tmp_path / "ray", address, env,
                   command=("sfm", "--no-prepare", "--matcher", "sequential", "--sequential-overlap", "2"))
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stdout[-3000:] + stderr[-3000:]
    assert_same_sfm(tmp_path / "local", tmp_path / "ray")
    summary = read_marker(tmp_path / "ray")["summary"]
    assert summary["matched_pairs"] == local.planned_pairs
    assert sum(w.get("pairs", 0) for w in summary["workers"].values()) == local.planned_pairs


def features_in(database: Path) -> int:
    """Photos with keypoints in ``database`` (0 while it does not exist or is locked)."""
    try:
        con = sqlite3.connect(f"file:{database}?mode=ro", uri=True, timeout=0.1)
        try:
            return con.execute("SELECT COUNT(*) FROM keypoints").fetchone()[0]
        finally:
            con.close()
    except sqlite3.Error:
        return 0


@needs_ray
def test_a_worker_killed_mid_extraction_costs_only_that_photo(photos, local_run, cluster, tmp_path):
    address, _, groups = cluster
    killed, stop = [], threading.Event()

    def killer() -> None:  # the first extraction task seen running is killed
        while not stop.is_set() and not killed:
            for pid in worker_processes(groups, b"ray::extract_photo"):
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                break
            time.sleep(0.005)

    thread = threading.Thread(target=killer)
    thread.start()
    try:
        summary = run_sfm(SfMConfig(executor="ray", ray_address=address), photos, tmp_path / "out")
    finally:
        stop.set()
        thread.join()
    assert killed, "no extraction task was seen running"
    assert summary.extracted == VIEWS and sum(w.get("photos", 0) for w in summary.workers.values()) == VIEWS
    assert_same_sfm(local_run, tmp_path / "out")


def _children(pid: int) -> list[int]:
    found = []
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(d.name))
        except (OSError, ValueError):
            continue
    return found


@needs_ray
def test_a_driver_killed_mid_extraction_resumes_without_extracting_again(photos, local_run, cluster, tmp_path):
    address, env, _ = cluster
    out = tmp_path / "out"
    proc = sfm_cli(photos, out, address, env)
    deadline = time.time() + 120
    while features_in(out / "database.db") < 1 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)
    children = _children(proc.pid)  # the isolated child that drives the cluster
    proc.kill()
    proc.communicate()
    while any(Path(f"/proc/{pid}").exists() for pid in children):  # it ends within 0.5 s of its parent
        assert time.time() < deadline
        time.sleep(0.05)
    done = features_in(out / "database.db")
    assert 1 <= done < VIEWS, f"the kill came too late to test anything ({done} photos extracted)"
    assert read_marker(out)["complete"] is False

    proc = sfm_cli(photos, out, address, env)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stdout[-3000:] + stderr[-3000:]
    summary = read_marker(out)["summary"]
    assert summary["extracted"] == VIEWS - done  # the photos in the database were not sent again
    assert sum(w.get("photos", 0) for w in summary["workers"].values()) == VIEWS - done
    assert f"features of {VIEWS - done} photos, matches of {PAIRS} pairs" in " ".join(stdout.replace("│", " ").split()), stdout  # the table may wrap it
    assert all(f"Ray worker {w}" in stdout for w in summary["workers"])
    assert_same_sfm(local_run, out)


def test_executor_options_are_checked_before_any_work(photos, tmp_path, monkeypatch):
    with pytest.raises(InputError, match="--executor local or --executor ray"):
        run_sfm(SfMConfig(executor="dask"), photos, tmp_path / "a")
    with pytest.raises(InputError, match="--ray-address is for --executor ray"):
        run_sfm(SfMConfig(ray_address="10.0.0.1:6379"), photos, tmp_path / "a")
    with socket_free_port() as port, pytest.raises(InputError, match="nothing answers at the Ray address"):
        run_sfm(SfMConfig(executor="ray", ray_address=f"127.0.0.1:{port}"), photos, tmp_path / "a")
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(DependencyError, match=r"pip install 'mvsrecon\[ray\]'"):
        run_sfm(SfMConfig(executor="ray"), photos, tmp_path / "a")
    assert not (tmp_path / "a").exists()
    # where it runs is not what it makes: a local run resumes on a cluster and the other way round
    assert hashed_config(SfMConfig(executor="ray", ray_address="h:1")) == hashed_config(SfMConfig())


class socket_free_port:
    """A loopback port nothing listens on (bound, not listening, for the block)."""

    def __enter__(self) -> int:
        import socket

        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        return self.sock.getsockname()[1]

    def __exit__(self, *_) -> None:
        self.sock.close()


@needs_ray
@pytest.mark.parametrize("command", ["sfm", "run"])
def test_an_unreachable_cluster_is_refused_before_sfm_starts(photos, tmp_path, capsys, command):
    import ray  # noqa: F401 - imported before the clock starts, as a rerun finds it

    from test_validation import in_process

    with socket_free_port() as port:
        code, err, seconds = in_process(capsys, command, photos, tmp_path / "out", "--executor", "ray",
                                        "--ray-address", f"127.0.0.1:{port}")
    assert code == 2 and "nothing answers at the Ray address" in err and seconds < 1.0, (code, err, seconds)
    assert not (tmp_path / "out").exists()
