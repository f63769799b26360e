"""Stopping the depth stage mid-view is bounded and silent, wherever the stop lands in the view."""
from __future__ import annotations

import sys
import threading
import time

import numpy as np

from mvsrecon.depth.base import DepthResult
from mvsrecon.depth.stage import LocalExecutor, ViewTask


class Images:
    """The one method of an ImageCache the executor calls."""

    def view_data(self, k: int):
        return f"view {k}"


class Finalised:
    """An object whose finaliser runs Python for 20 ms: an exception that lands there is printed as
    "Exception ignored in ..." and swallowed (torch and numba objects have finalisers too)."""

    def __del__(self):
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 0.02:
            pass


class InFinalisers:
    """A fake estimator whose first view spends its time in finalisers for ``seconds``, the others none."""

    name = "finalisers"

    def __init__(self, seconds: float):
        self.seconds, self.ended = seconds, threading.Event()

    def settings(self):
        return {}

    def estimate(self, ref, sources, depth_range):
        try:
            if ref == "view 1":
                deadline = time.perf_counter() + self.seconds
                while time.perf_counter() < deadline:
                    Finalised()  # dies at once: its __del__ runs here, in the estimate thread
            return DepthResult(depth=np.ones((2, 2), np.float32), confidence=np.ones((2, 2), np.float32))
        finally:
            self.ended.set()


def test_a_stop_that_lands_in_a_finaliser_is_bounded_and_silent(monkeypatch):
    """The stop used to be raised once: swallowed by a finaliser (with "Exception ignored in"
    printed), the view ran on and the caller waited for it up to 30 s (25 s seen under load)."""
    said = []
    monkeypatch.setattr(sys, "unraisablehook", said.append)
    monkeypatch.setattr(threading, "excepthook", said.append)
    estimator = InFinalisers(seconds=3.0)
    tasks = [ViewTask(k, f"v{k}", [], (1.0, 2.0)) for k in range(3)]
    outcomes = LocalExecutor().run(estimator, tasks, Images())
    assert next(outcomes).task.name == "v0"
    time.sleep(0.3)  # view 1 is in its finalisers now
    t0 = time.perf_counter()
    outcomes.close()
    stopped = time.perf_counter() - t0
    estimator.ended.wait(10)  # a view left running ends by itself (here: within its 3 s)
    for t in threading.enumerate():
        if t.name.startswith("mvsrecon-depth"):
            t.join(10)
    assert stopped < 2.0, stopped
    assert not [s for s in said if "_Cancelled" in repr(s.exc_type)], said
    assert not [t for t in threading.enumerate() if t.name.startswith("mvsrecon-depth")]
