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

    def _emit(self, status: str) -> None:
        name, _, total = self._open
        emit(self.progress, self.stage, "step", name, status, total=total, done=self._done if total else None)

    def begin(self, name: str, total: int | None = None) -> None:
        self.end()
        self._open, self._done = (name, time.perf_counter(), total), 0
        self._emit("begin")

    def advance(self, *_: Any) -> None:
        """One more item of the open counted step done."""
        self._done += 1
        self._emit("running")

    def end(self, status: str = "end") -> None:
        """End the open step (``status`` end or failed), if any."""
        if self._open is not None:
            self.times.append((self._open[0], round(time.perf_counter() - self._open[1], 3)))
            self._emit(status)
            self._open = None

    def __enter__(self) -> "Steps":
        return self

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        self.end("failed" if exc_type is not None else "end")
