"""Rich progress for the depth stage, driven by run_depth's ``progress(event, **info)`` callback."""
from __future__ import annotations

from statistics import mean

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table


class DepthProgress:
    """A bar over views with the estimator, the current view and the last view's time; a table at the end."""

    def __init__(self, console: Console):
        self.console = console
        self.bar: Progress | None = None
        self.task = None
        self.summary = None

    def __call__(self, event: str, **info) -> None:
        if event == "prepared":
            rep = info["report"]
            self.console.print(f"scene prepared: {len(rep.get('views', []))} views, "
                               f"{rep.get('pairs_scored', 0)} scored pairs")
            for w in rep.get("warnings", []):
                self.console.print(f"[yellow]warning:[/] {w}")
        elif event == "start":
            self.bar = Progress(TextColumn("[bold]{task.fields[estimator]}[/]"), BarColumn(), MofNCompleteColumn(),
                                TextColumn("{task.fields[view]}"), TextColumn("{task.fields[last]}"),
                                TimeElapsedColumn(), TimeRemainingColumn(), console=self.console)
            self.bar.start()
            self.task = self.bar.add_task("depth", total=info["total"], estimator=info["estimator"], view="", last="")
        elif event == "view" and self.bar is not None:
            phase = info["phase"]
            if phase == "begin":
                self.bar.update(self.task, view=info["name"])
            else:
                last = f"{info['seconds']:.1f} s/view" if phase == "done" else phase
                self.bar.update(self.task, advance=1, last=last)
        elif event == "end":
            if self.bar is not None:
                self.bar.stop()
            self.summary = info["summary"]
            self.console.print(depth_table(self.summary))


def depth_table(s) -> Table:
    table = Table(title="depth stage", show_header=False)
    table.add_column("", style="bold")
    table.add_column("")
    table.add_row("estimator", s.estimator)
    table.add_row("views computed", str(len(s.done)))
    table.add_row("views reused", str(len(s.reused)))
    table.add_row("views skipped", str(len(s.skipped)) + (": " + ", ".join(f"{k} ({v})" for k, v in
                                                                          list(s.skipped.items())[:5]) if s.skipped else ""))
    table.add_row("views failed", str(len(s.failed)) + (": " + ", ".join(f"{k} ({v})" for k, v in
                                                                        list(s.failed.items())[:5]) if s.failed else ""))
    if s.view_seconds:
        table.add_row("time", f"{s.seconds:.1f} s total, {mean(s.view_seconds):.2f} s per view")
    table.add_row("outputs", f"{s.out}/depth, confidence, normal, stereo/, preview/")
    table.add_row("stage complete", "yes" if s.complete else "no (other shards or failed views pending)")
    return table


class FusionProgress:
    """A bar over reference views with the running point count (run_fusion's callback)."""

    def __init__(self, console: Console):
        self.console = console
        self.bar: Progress | None = None
        self.task = None
        self.points = 0
        self.skipped = False
        """True when the stage was already done with these options (nothing fused)."""

    def __call__(self, event: str, **info) -> None:
        if event == "start":
            self.bar = Progress(TextColumn("[bold]fuse[/] {task.description}"), BarColumn(), MofNCompleteColumn(),
                                TextColumn("{task.fields[points]:>12,} points"), TimeElapsedColumn(),
                                TimeRemainingColumn(), console=self.console)
            self.bar.start()
            self.task = self.bar.add_task("views", total=info["total"], points=0)
        elif event == "view" and self.bar is not None:
            self.points += info["kept"]
            self.bar.update(self.task, advance=1, description=info["name"], points=self.points)
        elif event == "end":
            self.close()
        elif event == "skipped":
            self.skipped = True

    def close(self) -> None:
        """Stop the bar (also when the stage failed half-way)."""
        if self.bar is not None:
            self.bar.stop()
            self.bar = None
