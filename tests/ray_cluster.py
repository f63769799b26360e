"""A real multi-process Ray cluster on this machine for the ``--executor ray`` tests: a head and
a separately started worker node, one CPU each, on loopback, with token authentication.

The nodes are started with ``ray start --block`` in process groups of their own and stopped by
killing those groups, not with ``ray stop``, which stops every Ray process on the machine.
"""
from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Iterator

import pytest

TOKEN = secrets.token_hex(16)
"""The auth token of every cluster this test process starts: Ray reads a driver's token once per
process and keeps it, so a second cluster with a token of its own would refuse this process."""


@contextlib.contextmanager
def loopback_cluster() -> Iterator[tuple[str, dict, list[int]]]:
    """(address, the environment that reaches the cluster (its auth token; also set in this
    process for in-process drivers), the process group of each node)."""
    import ray

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"127.0.0.1:{port}"
    env = {**os.environ, "RAY_AUTH_TOKEN": TOKEN, "RAY_USAGE_STATS_ENABLED": "0",
           "PYTHONUNBUFFERED": "1"}
    root = Path(tempfile.mkdtemp(prefix="ray"))  # short: Ray's socket paths live under it
    ray_cli = [sys.executable, "-c", "from ray.scripts.scripts import main; main()", "start", "--block",
               "--num-cpus", "1", "--object-store-memory", str(100 << 20)]
    nodes = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RAY_AUTH_TOKEN", env["RAY_AUTH_TOKEN"])
        try:
            for name, args in (("head", ["--head", "--port", str(port), "--include-dashboard=false"]),
                               ("worker", ["--address", address])):
                (root / name).mkdir()
                nodes.append(subprocess.Popen([*ray_cli, *args, "--temp-dir", str(root / name / "tmp")],
                                              cwd=root / name, env=env, start_new_session=True,
                                              stdout=open(root / f"{name}.log", "w"), stderr=subprocess.STDOUT))
            deadline = time.time() + 90
            while True:
                try:
                    ray.init(address=address, logging_level="WARNING", log_to_driver=False)
                    break
                except (ConnectionError, RuntimeError):
                    assert time.time() < deadline, (root / "head.log").read_text()[-3000:]
                    time.sleep(1)
            try:
                while sum(n["Alive"] for n in ray.nodes()) < 2:
                    assert time.time() < deadline, (root / "worker.log").read_text()[-3000:]
                    time.sleep(0.5)
            finally:
                ray.shutdown()
            yield address, env, [p.pid for p in nodes]
        finally:
            for proc in reversed(nodes):  # the worker node first, then the head
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait()
            shutil.rmtree(root, ignore_errors=True)


def worker_processes(groups: list[int], title: bytes) -> list[int]:
    """PIDs of the Ray worker processes whose title starts with ``title`` (``ray::Worker`` for an
    actor, ``ray::<function>`` for a task while it runs) of the nodes whose ``ray start`` leads
    the process ``groups``: children of those nodes' raylets."""
    procs = {}
    for d in Path("/proc").iterdir():
        try:
            stat = (d / "stat").read_text().rsplit(")", 1)[1].split()
            procs[int(d.name)] = (int(stat[1]), int(stat[2]), (d / "cmdline").read_bytes())
        except (ValueError, OSError):
            continue
    node_procs = {pid for pid, (_, pgid, _) in procs.items() if pgid in groups}
    return [pid for pid, (ppid, _, cmd) in procs.items() if ppid in node_procs and cmd.startswith(title)]
