"""The viewer of a command that is working (``run --view``, ``infer --view``), fed by its progress events.

:class:`LiveFeed` is a ``progress`` callback (:data:`mvsrecon.stage.Progress`). Called on the
command's thread, it only queues the event; one thread of its own reads what the stage just wrote
and updates the viewer: the cameras (and SfM points) when SfM ends, each view's depth map as the
depth stage writes it (its frustum changes colour, the panel shows its maps), the cloud when fusion
ends, and the progress and stage summaries in the panel. It only reads (every file it reads was
written atomically before its event), so the command writes the same bytes with it or without it;
an error of its own is shown in the panel and never reaches the command.
"""
from __future__ import annotations

import dataclasses
import queue
import threading
from pathlib import Path
from typing import Any

from mvsrecon.stage import Event

from .content import find_content
from .server import Viewer


class LiveFeed:
    """Feeds ``viewer`` from the events of a command writing ``folder``; ``also``: folders whose
    content to show until ``folder`` has its own (infer's input workspace when it writes elsewhere)."""

    def __init__(self, viewer: Viewer, folder: str | Path, also: tuple[str | Path, ...] = ()):
        self.viewer, self.folder = viewer, Path(folder)
        self._events: queue.Queue[Event | None] = queue.Queue()
        self._lines: dict[str, str] = {}
        self._summaries: dict[str, str] = {}
        self._messages: list[str] = []
        self._loop: dict[str, Any] = {}
        self.errors: list[str] = []
        # what is there already (a resumed run, infer's input), shown on the calling thread: reading a
        # COLMAP model imports pycolmap, whose signal handlers are set right only on the main thread
        for path in (self.folder, *map(Path, also)):
            content = find_content(path, strict=False)
            if content.cameras or content.cloud is not None:
                viewer.show(content)
                break
        self._thread = threading.Thread(target=self._work, name="mvsrecon-viewer", daemon=True)
        self._thread.start()

    def __call__(self, ev: Event) -> None:
        self._events.put(ev)

    def close(self, timeout: float = 30.0) -> None:
        """Handle the events queued so far, then stop the thread."""
        self._events.put(None)
        self._thread.join(timeout)

    # ------------------------------------------------------------------ the thread

    def _work(self) -> None:
        while True:
            ev = self._events.get()
            if ev is None:
                return
            try:
                self._handle(ev)
            except Exception as e:  # noqa: BLE001 - the viewer's trouble must not stop the command
                self.errors.append(f"{type(e).__name__}: {e}")
                self.viewer.set_summaries(self._summary_text() + f"\n\nviewer error: {type(e).__name__}: {e}")

    def _handle(self, ev: Event) -> None:
        self._note(ev)
        if ev.kind == "end" and ev.stage == "sfm":
            self._show(find_content(self.folder, strict=False), cameras_only=True)
        elif ev.stage == "depth" and ev.kind == "start":
            self._show(find_content(self.folder, strict=False), cameras_only=True)
        elif ev.stage == "depth" and ev.kind == "item" and ev.status in ("done", "reused"):
            self.viewer.mark_depth(ev.name)
        elif ev.stage == "depth" and ev.kind == "end":
            content = find_content(self.folder, strict=False)
            if content.depth_root is not None and content.depth_root != self.viewer.depth_root:
                self._show(content, cameras_only=True)
            else:
                self.viewer.refresh_depth()  # a skipped stage has no item events
        elif ev.stage == "fusion" and ev.kind == "end":
            content = find_content(self.folder, strict=False)
            if content.cloud is not None:
                self.viewer.show_cloud(content.cloud)

    def _show(self, content, cameras_only: bool = False) -> None:  # noqa: ANN001
        if content.cameras:
            self.viewer.show_cameras(content.cameras, content.depth_root)
        if content.sparse_xyz is not None and not self.viewer.has_sparse:
            self.viewer.show_sparse(content.sparse_xyz, content.sparse_rgb)
        if not cameras_only and content.cloud is not None:
            self.viewer.show_cloud(content.cloud)

    # ------------------------------------------------------------------ the panel

    def _note(self, ev: Event) -> None:
        """Update the progress lines and stage summaries with ``ev``."""
        stage = ev.stage
        if ev.kind == "start":
            self._loop[stage] = {"total": ev.total, "done": ev.done or 0, "what": ev.name or "items"}
            self._lines[stage] = f"**{stage}**: 0/{ev.total} {ev.name or 'items'}"
        elif ev.kind == "item" and stage in self._loop:
            loop = self._loop[stage]
            loop["done"] = ev.done if ev.done is not None else loop["done"] + 1
            self._lines[stage] = f"**{stage}**: {loop['done']}/{loop['total']} {loop['what']} (last: {ev.name} {ev.status})"
        elif ev.kind == "step":
            word = {"begin": "…", "end": "done", "failed": "FAILED", "interrupted": "interrupted"}.get(ev.status)
            count = f" {ev.done or 0}/{ev.total}" if ev.total else ""
            self._lines[stage] = f"**{stage}**: {ev.name} {word or count}"
        elif ev.kind == "message":
            self._messages = (self._messages + [f"{ev.status}: {ev.name}"])[-5:]
        elif ev.kind == "end":
            self._lines[stage] = f"**{stage}**: {'already done' if ev.status == 'skipped' else 'done'}"
            summary = ev.info.get("summary")
            if summary is not None:
                self._summaries[stage] = summary_line(summary)
            self.viewer.set_summaries(self._summary_text())
        self.viewer.set_progress("  \n".join([*self._lines.values(), *self._messages]))

    def _summary_text(self) -> str:
        return "  \n".join(f"**{stage}**: {text}" for stage, text in self._summaries.items())


def summary_line(summary: Any, most: int = 6) -> str:
    """The first ``most`` numbers, words and switches of a stage summary (a dataclass), as one line."""
    if not dataclasses.is_dataclass(summary):
        return str(summary)[:200]
    parts = []
    for f in dataclasses.fields(summary):
        value = getattr(summary, f.name)
        if isinstance(value, bool) or not isinstance(value, (int, float, str)) or value in ("", None):
            continue
        parts.append(f"{f.name.replace('_', ' ')} {value:,.1f}" if isinstance(value, float)
                     else f"{f.name.replace('_', ' ')} {value:,}" if isinstance(value, int)
                     else f"{f.name.replace('_', ' ')} {value}")
        if len(parts) == most:
            break
    return ", ".join(parts)
