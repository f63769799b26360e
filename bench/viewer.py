"""The viewer's cost: what ``run --view`` adds to a run, and how long a 5-million-point cloud takes to open.

1. ``mvsrecon run`` on the bundled sample, taking turns: without the viewer, with ``--view`` and no
   browser, and with ``--view`` and a client that receives everything the server sends (a websocket
   that reads and drops, what a browser on another machine costs the server, without drawing it on
   this machine's cores). Time: start of the process to its exit, or to the line saying the run is
   finished and the viewer stays open. The clouds' sha256 must be equal.
2. ``mvsrecon view BIG.ply`` on a synthetic cloud of ``--points`` points: seconds until the URL is
   printed (PLY read, budget, scene ready) and until headless Chromium (SwiftShader, on this
   machine's cores) shows it (5 % of the middle of the picture, away from the panel, drawn), at
   the default budget, at a few others and with every point sent; a fresh Chromium each time, so
   the time includes its start.

    python bench/viewer.py                     # 2 turns, 5,000,000 points
    python bench/viewer.py --turns 3 --points 2000000
"""
from __future__ import annotations

import argparse
import hashlib
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_line  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200", "PYTHONPATH": str(ROOT)}


class Proc:
    """A child whose output lines are collected; ``seen(pattern)`` waits for one."""

    def __init__(self, args: list[str]):
        self.t0 = time.perf_counter()
        self.proc = subprocess.Popen([sys.executable, "-m", "cli.main", *args], cwd=ROOT, env=ENV, text=True,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        self.lines: list[tuple[float, str]] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append((time.perf_counter() - self.t0, line))

    def seen(self, pattern: str, timeout: float = 900) -> tuple[float, re.Match]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for t, line in list(self.lines):
                m = re.search(pattern, line)
                if m:
                    return t, m
            if self.proc.poll() is not None and not self.reader.is_alive():
                break
            time.sleep(0.02)
        raise RuntimeError(f"no {pattern!r} in:\n" + "".join(line for _, line in self.lines)[-3000:])

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        self.proc.wait(60)


def drain(url: str, counted: list[int]) -> None:
    """Receive and drop every message of the viewer at ``url`` (a browser's share of the server's work)."""
    import viser
    from websockets.sync.client import connect

    ws = connect(url.replace("http://", "ws://"), subprotocols=[f"viser-v{viser.__version__}"], max_size=None)
    try:
        while True:
            counted[0] += len(ws.recv())
    except Exception:  # noqa: BLE001 - the server stopped
        pass


def one_run(mode: str, out: Path) -> tuple[float, str, int]:
    """(seconds, sha256 of fused.ply, bytes a client received) of one run of the sample."""
    args = ["run", str(ROOT / "sample_scenes" / "objects" / "images"), str(out)]
    if mode == "plain":
        p = Proc(args)
        p.proc.wait()
        seconds = time.perf_counter() - p.t0
        received = 0
    else:
        p = Proc(args + ["--view", "--port", "0"])
        counted = [0]
        if mode == "view + client":
            _, m = p.seen(r"viewer: (http://\S+)", 120)
            threading.Thread(target=drain, args=(m.group(1), counted), daemon=True).start()
        seconds, _ = p.seen("stays open")
        time.sleep(1.0)  # the client gets the last messages
        received = counted[0]
        p.stop()
    if p.proc.returncode not in (0, 130):
        raise RuntimeError(f"{mode}: exit {p.proc.returncode}:\n" + "".join(line for _, line in p.lines)[-3000:])
    return seconds, hashlib.sha256((out / "fused.ply").read_bytes()).hexdigest(), received


def overhead(turns: int, work: Path) -> None:
    modes = ["plain", "view", "view + client"]
    times: dict[str, list[float]] = {m: [] for m in modes}
    clouds, received = set(), []
    for turn in range(turns):
        for mode in modes[turn % 3:] + modes[: turn % 3]:  # take turns: each mode runs first once in three
            out = work / f"run-{turn}-{mode.replace(' ', '')}"
            seconds, sha, got = one_run(mode, out)
            times[mode].append(seconds)
            clouds.add(sha)
            if got:
                received.append(got)
            shutil.rmtree(out)
            print(f"  turn {turn} {mode}: {seconds:.1f} s", flush=True)
    base = sum(times["plain"]) / turns
    print("\n| run of the sample | seconds (each turn) | mean | vs without |")
    print("|---|---|---|---|")
    for mode in modes:
        mean = sum(times[mode]) / turns
        print(f"| {mode} | {', '.join(f'{t:.1f}' for t in times[mode])} | {mean:.1f} | {100 * (mean / base - 1):+.1f} % |")
    print(f"\nclouds byte-identical: {len(clouds) == 1}; the client received "
          f"{', '.join(f'{b / 1e6:.1f}' for b in received)} MB")


def big_cloud(points: int, path: Path) -> None:
    """A fused-like cloud of ``points`` points: four textured spheres, confidence and num_views."""
    import numpy as np

    from mvsrecon.io.ply import write_ply

    rng = np.random.default_rng(0)
    d = rng.normal(size=(points, 3)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    which = rng.integers(0, 4, points)
    centres = np.array([[0, 0, 4], [1.5, 0, 5], [-1.5, 0.5, 5], [0, -1.2, 6]], np.float32)
    xyz = centres[which] + d * 0.6
    rgb = (np.stack([128 + 120 * np.sin(5 * d[:, 0]), 128 + 120 * np.sin(7 * d[:, 1]), 100 + 90 * which / 3], 1)
           ).astype(np.uint8)
    write_ply(path, xyz, rgb=rgb, normals=d, extra={"confidence": rng.random(points, dtype=np.float32),
                                                    "num_views": np.full(points, 2, np.uint8)})


def open_time(points: int, work: Path) -> None:
    from viewer.browser import Browser, drawn_in, find_chromium

    path = work / "big.ply"
    t = time.perf_counter()
    big_cloud(points, path)
    print(f"\n{points:,}-point PLY: {path.stat().st_size / 1e6:.0f} MB, written in {time.perf_counter() - t:.1f} s")
    print("\n| `mvsrecon view` of the cloud | points sent | URL printed (s) | drawn in Chromium (s) |")
    print("|---|---|---|---|")
    from viewer.config import ViewerConfig

    default = ViewerConfig().max_points
    for budget in sorted({1000, default, 1_000_000, points}):  # 1,000 points: Chromium's start and the page alone
        args = ["view", str(path), "--port", "0", "--max-points", str(budget)]
        p = Proc(args)
        try:
            t_url, m = p.seen(r"\): (http://\S+)", 300)
            _, kept = p.seen(r"cloud: (.*)", 10)
            drawn = float("nan")
            if find_chromium():
                with Browser(1000, 700) as browser:
                    browser.open(m.group(1), timeout=300)
                    browser.wait_for(lambda p: drawn_in(p, share=0.05), timeout=300, interval=0.2)
                    drawn = time.perf_counter() - p.t0
        finally:
            p.stop()
        print(f"| --max-points {budget:,}{' (default)' if budget == default else ''} | {kept.group(1).strip()} "
              f"| {t_url:.1f} | {drawn:.1f} |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--turns", type=int, default=2, help="runs of each mode")
    parser.add_argument("--points", type=int, default=5_000_000, help="points of the big cloud")
    parser.add_argument("--skip-runs", action="store_true", help="only the big cloud")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="mvsrecon-bench-viewer-"))
    try:
        print(machine_line())
        if not args.skip_runs:
            overhead(args.turns, work)
        open_time(args.points, work)
        print(f"\n{machine_line()}")
        print(subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
