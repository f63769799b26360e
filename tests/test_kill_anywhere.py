"""`mvsrecon run` killed with SIGKILL anywhere (the SfM child process included), then resumed by
running the same command again, ends with the uninterrupted run's bytes, in another folder."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from mvsrecon.synthetic import SyntheticConfig, run_synthetic
from test_reproducible import data_digests, database_rows

pytestmark = pytest.mark.slow
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
ARGS = ("--num-src", "4")  # every core: the threaded paths run as a user's run would
SFM_STEPS = ("checking images", "extracting features", "planning pairs (exhaustive)", "matching",
             "mapping (incremental)", "undistorting")
MOMENTS = [("sfm: checking images", 0.5), ("sfm: extracting features", 0.5), ("sfm: matching", 0.5),
           ("sfm: mapping (incremental)", 0.5), ("sfm: undistorting", 0.5), ("depth", 0.25), ("depth", 0.75),
           ("fusion", 0.5)]
"""(segment, fraction): kill that fraction of the uninterrupted run's segment duration after the
killed run prints the segment's first line."""


def segment_lines(segment: str) -> tuple[re.Pattern, re.Pattern]:
    """The progress lines (plain output) that begin and end ``segment``."""
    if segment.startswith("sfm: "):
        step = re.escape(segment)
        return re.compile(step + " …"), re.compile(step + " done")
    return re.compile(segment + r": \d+ views to do"), re.compile(segment + r": (\d+)/\1 views")


class Run:
    """One ``mvsrecon run`` in its own process group, its output lines timed as they come."""

    def __init__(self, images: Path, out: Path):
        self.start = time.monotonic()
        self.proc = subprocess.Popen([sys.executable, "-m", "cli.main", "run", str(images), str(out), *ARGS],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV,
                                     start_new_session=True)
        self.lines: list[tuple[float, str]] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append((time.monotonic() - self.start, line.rstrip()))

    def wait_for(self, pattern: re.Pattern, timeout: float = 600) -> float:
        """Seconds since the start at which a line matching ``pattern`` came."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for t, line in self.lines:
                if pattern.search(line):
                    return t
            assert self.proc.poll() is None or self.reader.is_alive(), "\n".join(l for _, l in self.lines)[-3000:]
            time.sleep(0.01)
        raise AssertionError(f"no line matching {pattern.pattern}")

    def kill(self) -> float:
        """SIGKILL the whole process group and any descendant that left it; seconds since start."""
        when = time.monotonic() - self.start
        family = descendants(self.proc.pid)
        os.killpg(self.proc.pid, signal.SIGKILL)
        for pid in family:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.proc.wait()
        self.reader.join()
        return when

    def finish(self) -> int:
        self.proc.wait()
        self.reader.join()
        return self.proc.returncode


def on_disk(out: Path) -> str:
    """What a kill left in ``out``: the SfM stage's files in progress, depth views and cloud done."""
    names = [n for n in ("database.db", ".database.import.db", ".mapping", ".sparse.tmp", ".dense.tmp", "sparse", "dense")
             if (out / n).exists()]
    views = len(list((out / "dense" / "views").glob("*.json")))
    return ", ".join(names + [f"{views} depth view records"] * bool(views) + ["fusion/fused.ply"] *
                     (out / "fusion" / "fused.ply").exists()) or "nothing"


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (from /proc)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def test_kill_9_at_eight_moments_across_the_stages_then_resume_gives_the_same_cloud(tmp_path):
    scene = tmp_path / "scene"
    run_synthetic(SyntheticConfig(seed=4, views=8, width=320, height=240), scene)
    images = scene / "images"

    ref = Run(images, tmp_path / "ref")
    assert ref.finish() == 0, "\n".join(l for _, l in ref.lines)[-3000:]
    timeline = {}
    for segment in dict.fromkeys(s for s, _ in MOMENTS):
        begin, end = segment_lines(segment)
        timeline[segment] = (ref.wait_for(begin), ref.wait_for(end))
    expected = data_digests(tmp_path / "ref")
    print(f"\nuninterrupted run: {ref.lines[-1][0]:.2f} s; segments (s since start): "
          + ", ".join(f"{s} {a:.2f}-{b:.2f}" for s, (a, b) in timeline.items()))

    report = []
    for k, (segment, fraction) in enumerate(MOMENTS):
        out = tmp_path / f"killed{k}"
        run = Run(images, out)
        begin_at = run.wait_for(segment_lines(segment)[0])
        a, b = timeline[segment]
        time.sleep(max(0.0, begin_at + fraction * (b - a) - (time.monotonic() - run.start)))
        assert run.proc.poll() is None, f"the run ended before the kill in {segment}"
        when = run.kill()
        fell_in = [re.sub(r"^\[[\d:]+\] ", "", line) for t, line in run.lines
                   if t <= when and re.search(r"(sfm|prepare|depth|fusion): ", line)]
        left = on_disk(out)
        rerun = Run(images, out)
        assert rerun.finish() == 0, "\n".join(l for _, l in rerun.lines)[-3000:]
        got = data_digests(out)
        report.append((k + 1, f"{when:.2f}", segment, fraction, fell_in[-1] if fell_in else "(before any stage)",
                       left, got["fused.ply"] == expected["fused.ply"]))
        print("kill %d at %s s (aimed: %s at %.2f of it), last line before it: %s; left on disk: %s; "
              "resumed cloud identical: %s" % report[-1])
        assert got == expected, sorted(set(got) ^ set(expected) | {k for k in expected if got.get(k) != expected[k]})
        assert database_rows(out / "database.db") == database_rows(tmp_path / "ref" / "database.db")
    assert len(report) == 8
