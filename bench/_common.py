"""Helpers shared by the benchmarks: memory of this process, the machine line, child processes.

Every benchmark runs each configuration in a fresh subprocess so that its peak memory
(``VmHWM``, the resident-set high-water mark since exec) is its own; the child prints one
``RESULT {json}`` line that :func:`run_child` parses.
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from typing import Any


def status_mb(key: str = "VmHWM") -> float:
    """VmRSS (now) or VmHWM (peak since exec) of this process in MB; ru_maxrss where /proc is absent."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource  # noqa: PLC0415
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_line(threads: int | None = None) -> str:
    """CPU, cores, load, GPU and library versions, for the line under a benchmark's table."""
    import torch  # noqa: PLC0415

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    mem = ""
    try:
        with open("/proc/meminfo") as f:
            mem = f", {int(f.readline().split()[1]) / 2 ** 20:.0f} GiB RAM"
    except OSError:
        pass
    thr = f", {threads} torch thread(s)" if threads else ""
    return (f"{cpu_model()}, {os.cpu_count()} cores{mem}, load {load:.1f}{thr}; {gpu}; "
            f"python {platform.python_version()}, torch {torch.__version__}")


def emit(result: dict[str, Any]) -> None:
    """Print a child's result line."""
    print("RESULT " + json.dumps(result, default=str), flush=True)


def run_child(cmd: list[str], *, threads: int | None = None, env: dict[str, str] | None = None) -> dict[str, Any]:
    """Run ``cmd`` (a benchmark script in child mode); its RESULT dict, or {"error": last stderr line}."""
    env = {**os.environ, **(env or {})}
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    p = subprocess.run([sys.executable, *cmd], capture_output=True, text=True, env=env)
    for line in reversed(p.stdout.splitlines()):
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    lines = p.stderr.strip().splitlines() or [f"exit code {p.returncode}"]
    return {"error": lines[-1], "stderr": p.stderr[-3000:]}


def print_result(r: dict[str, Any], row: Any) -> None:
    """A child's result as JSON, then as its table row with the load average now."""
    print(json.dumps(r), flush=True)
    print(row(r), f"(load {os.getloadavg()[0]:.2f})", flush=True)


def print_table(header: str, results: list[dict[str, Any]], row: Any) -> None:
    """The markdown table of ``results`` under ``header``, then the machine and the load after."""
    print()
    print(header)
    for r in results:
        print(row(r))
    print(f"\n{machine_line()}; load after: {os.getloadavg()}")
