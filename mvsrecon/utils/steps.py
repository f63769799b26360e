"""A stage's named steps, reported as "step" progress events and timed."""
from __future__ import annotations

import time
from typing import Any

from ..stage import Progress, emit


class Steps:
    """One step open at a time: :meth:`begin` ends the open one, :meth:`advance` counts an item of
    a counted step, leaving the ``with`` block by an exception marks the open step failed.
    ``times`` holds ``(step, seconds)`` of every step ended, in order."""

    def __init__(self, progress: Progress | None, stage: str):
        self.progress, self.stage = progress, stage
        self.times: list[tuple[str, float]] = []
        self._open: tuple[str, float, int | None] | None = None
        self._done = 0

    def begin(self, name: str, total: int | None = None) -> None:
        self.end()
        self._open, self._done = (name, time.perf_counter(), total), 0
        emit(self.progress, self.stage, "step", name, "begin", total=total, done=0 if total else None)

    def advance(self, *_: Any) -> None:
        """One more item of the open counted step done."""
        if self._open is not None:
            self._done += 1
            emit(self.progress, self.stage, "step", self._open[0], "running", total=self._open[2], done=self._done)

    def end(self, status: str = "end") -> None:
        """End the open step (``status`` end or failed); nothing when none is open."""
        if self._open is None:
            return
        name, start, total = self._open
        self._open = None
        self.times.append((name, round(time.perf_counter() - start, 3)))
        emit(self.progress, self.stage, "step", name, status, total=total, done=self._done if total else None)

    def __enter__(self) -> "Steps":
        return self

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        self.end("failed" if exc_type is not None else "end")
