"""Draws the progress events of every stage (``mvsrecon.stage.Event``).

On a terminal: a rich bar per loop (``start``/``item``) and one line per step (a spinner, then a tick
or a red cross). Elsewhere (a log file, nohup, a batch job) there is no terminal to redraw, so the
same state is printed as plain lines: a step's begin and end and every message at once, loop
progress at most every ``min_interval`` seconds and, while work goes on, at least every
``max_interval`` seconds (a heartbeat), so a log never goes silent through a long view.
"""
from __future__ import annotations

import threading
import time
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.progress import TimeRemainingColumn
from rich.text import Text

from mvsrecon.stage import Event


class _StatusColumn(SpinnerColumn):
    """A spinner while a step runs, a green tick when it ended, a red cross when it failed."""

    def render(self, task):  # noqa: ANN001
        if task.fields.get("failed"):
            return Text("✗", style="red")
        if task.finished:
            return Text("✓", style="green")
        return super().render(task)


class _CountColumn(MofNCompleteColumn):
    """done/total where the total is known (a loop, a counted step); nothing for an opaque step."""

    def render(self, task):  # noqa: ANN001
        return super().render(task) if task.total is not None and not task.fields.get("opaque") else Text("")


def _item_text(ev: Event, points: int) -> str:
    """What a finished item shows beside the bar: its time, the running point count, or its status."""
    if ev.status not in ("", "done"):
        return f"{ev.name}: {ev.status}"
    i = ev.info
    parts = [ev.name]
    if "loss" in i:
        parts.append(f"loss {i['loss']:.4f}")
    if "samples_per_s" in i:
        parts.append(f"{i['samples_per_s']:.2f} samples/s")
    if "seconds" in i:
        parts.append(f"{i['seconds']:.1f} s")
    if "points" in i:
        parts.append(f"{points:,} points")
    if "worker" in i:
        parts.append(f"on {i['worker']}" + (f" (retry {i['retries']})" if i.get("retries") else ""))
    return "  ".join(parts)


class ProgressView:
    """A ``progress`` callback for any stage; ``skipped`` names the stages found already done.

    Use as a context manager (or call :meth:`close`) so bars stop and the heartbeat ends even when
    the stage fails half-way.
    """

    def __init__(self, console: Console, *, plain: bool | None = None, min_interval: float = 10.0,
                 max_interval: float = 30.0, unasked: set[str] = frozenset()):
        self.console = console
        self.unasked = unasked  # flags not given: their notes ("--num-src 10: ...") are left out
        self.plain = (not console.is_terminal) if plain is None else plain
        self.min_interval, self.max_interval = min_interval, max_interval
        self.skipped: set[str] = set()
        self._bar: Progress | None = None
        self._loop: dict[str, Any] = {}
        self._steps: dict[str, Any] = {}
        self._state = ""
        self._last_print = 0.0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._heartbeat: threading.Thread | None = None

    # -------------------------------------------------------------- events

    def __call__(self, ev: Event) -> None:
        with self._lock:
            getattr(self, f"_on_{ev.kind}", self._on_unknown)(ev)

    def _on_unknown(self, ev: Event) -> None:
        pass

    def _on_start(self, ev: Event) -> None:
        self._loop = {"stage": ev.stage, "what": ev.name or "items", "total": ev.total, "done": ev.done or 0, "points": 0,
                      "t0": time.perf_counter(), "last": ""}
        if self.plain:
            self._line(f"{ev.stage}: {ev.total} {self._loop['what']} to do")
            self._start_heartbeat()
            return
        bar = self._ensure_bar()
        self._loop["task"] = bar.add_task(f"[bold]{ev.stage}[/] {self._loop['what']}", total=ev.total, last="",
                                          completed=self._loop["done"], failed=False, opaque=False)

    def _on_item(self, ev: Event) -> None:
        loop = self._loop
        if not loop:
            return
        loop["done"] = ev.done if ev.done is not None else loop["done"] + 1
        loop["points"] += int(ev.info.get("points", 0))
        loop["last"] = _item_text(ev, loop["points"])
        if self.plain:
            if time.perf_counter() - self._last_print >= self.min_interval or loop["done"] == loop["total"]:
                self._line(self._loop_state())
        elif self._bar is not None:
            self._bar.update(loop["task"], completed=loop["done"], last=loop["last"])

    def _on_step(self, ev: Event) -> None:
        key = (ev.stage, ev.name)
        if self.plain:
            if ev.status == "begin":
                self._steps[key] = time.perf_counter()
                self._state = f"{ev.stage}: {ev.name} …"
                self._line(self._state)
                self._start_heartbeat()
            elif ev.status in ("end", "failed", "interrupted"):
                seconds = time.perf_counter() - self._steps.pop(key, time.perf_counter())
                word = {"end": "done", "failed": "FAILED"}.get(ev.status, ev.status)
                self._line(f"{ev.stage}: {ev.name} {word} ({seconds:.1f} s)")
                self._state = ""
            else:
                self._state = f"{ev.stage}: {ev.name} {ev.done or 0}/{ev.total or '?'}"
            return
        bar = self._ensure_bar()
        if ev.status == "begin":
            self._steps[key] = bar.add_task(ev.name, total=ev.total, last="", failed=False, opaque=ev.total is None)
        elif key in self._steps:
            task = self._steps[key]
            if ev.status == "end":
                total = bar.tasks[task].total or 1
                bar.update(task, total=total, completed=total)
            elif ev.status == "failed":
                bar.update(task, description=f"[red]{ev.name}[/]", failed=True)
                bar.stop_task(task)
            elif ev.status == "interrupted":
                bar.update(task, description=f"[yellow]{ev.name} (interrupted)[/]")
                bar.stop_task(task)
            else:
                bar.update(task, total=ev.total, completed=ev.done or 0, opaque=ev.total is None)

    def _on_message(self, ev: Event) -> None:
        if ev.name.split(" ", 1)[0].rstrip(":") in self.unasked:
            return
        style = "yellow" if ev.status == "warning" else "dim"
        label = "warning: " if ev.status == "warning" else ""
        self.console.print(f"[{style}]{label}[/]{ev.name}" if label else f"[{style}]{ev.name}[/]", highlight=False)

    def _on_end(self, ev: Event) -> None:
        if ev.status == "skipped":
            self.skipped.add(ev.stage)
            self.console.print(f"[dim]{ev.stage}: reused (done before with the same options)[/]",
                               highlight=False)
        if self.plain and self._loop.get("stage") == ev.stage and 0 < self._loop["done"] != self._loop["total"]:
            self._line(self._loop_state())
        if self._loop.get("stage") == ev.stage:
            self._loop = {}
        self._stop_bar()

    # -------------------------------------------------------------- drawing

    def _ensure_bar(self) -> Progress:
        if self._bar is None:
            self._bar = Progress(_StatusColumn(), TextColumn("{task.description}"), BarColumn(), _CountColumn(),
                                 TextColumn("{task.fields[last]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                                 console=self.console)
            self._bar.start()
        return self._bar

    def _stop_bar(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None
            self._steps.clear()

    def _loop_state(self) -> str:
        loop = self._loop
        elapsed = time.perf_counter() - loop["t0"]
        text = f"{loop['stage']}: {loop['done']}/{loop['total']} {loop['what']}, {elapsed:.0f} s"
        return text + (f" (last: {loop['last']})" if loop["last"] else "")

    def _line(self, text: str) -> None:
        self.console.print(f"[{time.strftime('%H:%M:%S')}] {text}", highlight=False, soft_wrap=True)
        self._last_print = time.perf_counter()

    def _start_heartbeat(self) -> None:
        if self._heartbeat is None:
            self._heartbeat = threading.Thread(target=self._beat, name="mvsrecon-progress", daemon=True)
            self._heartbeat.start()

    def _beat(self) -> None:
        while not self._stop.wait(1.0):
            with self._lock:
                if time.perf_counter() - self._last_print < self.max_interval:
                    continue
                if self._loop:
                    self._line(self._loop_state() + " …")
                elif self._state:
                    self._line(self._state + " (still running)")

    def close(self) -> None:
        """Stop every bar and the heartbeat (also when a stage failed half-way)."""
        self._stop.set()
        with self._lock:
            self._stop_bar()

    def __enter__(self) -> "ProgressView":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
