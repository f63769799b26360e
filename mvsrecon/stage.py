"""The stage contract: the ``stage.json`` marker, typed summaries and progress events.

Every stage (sfm, prepare, depth, fusion, train, synthetic) is a function
``run_x(conf, inputs…, out, *, overwrite=False, progress=None) -> XSummary`` that

* calls :func:`check_stage` first: no marker, or the same config unfinished: run (resume);
  the same config finished: skip; a different config: :class:`StageConfigError` naming the
  changed options, unless ``overwrite``;
* reports progress only through ``progress(Event)`` (the CLI draws it; the library never does);
* writes its outputs atomically and :func:`write_marker` last, with its summary, a dataclass
  that is also what the function returns.

A marker belongs to what its stage wrote: a stage whose output is a folder keeps it in
``FOLDER/stage.json``; a stage whose output is one file (a fused cloud) keeps it beside that
file as ``FILE.stage.json``, so two outputs in one folder do not share a marker.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Mapping

from . import __version__
from .config import changed_keys, config_hash, to_dict
from .errors import StageConfigError
from .io.atomic import write_json_atomic

MARKER = "stage.json"


def marker_path(target: str | Path) -> Path:
    """Where the marker of ``target`` lives: ``DIR/stage.json`` for a folder output,
    ``FILE.stage.json`` for a file output (a path with a suffix, such as ``fused.ply``)."""
    target = Path(target)
    if target.name == MARKER or target.name.endswith(f".{MARKER}"):  # already a marker
        return target
    if target.suffix and not target.is_dir():
        return target.with_name(f"{target.name}.{MARKER}")
    return target / MARKER


@dataclass
class StageState:
    """What :func:`check_stage` found: ``done`` (skip) or not, and the marker it read.
    ``restarted``: the folder held this stage unfinished with another config, so whatever it left
    is not to be resumed (the marker is gone; the stage discards its partial outputs)."""

    done: bool
    previous: dict | None
    restarted: bool = False

    def summary(self, cls: type) -> Any:
        """The summary the marker holds, as the stage's summary dataclass ``cls`` (fields the
        marker lacks keep their defaults): what a skipped stage returns."""
        stored = (self.previous or {}).get("summary", {})
        return cls(**{f.name: stored[f.name] for f in fields(cls) if f.name in stored})


def read_marker(target: str | Path) -> dict | None:
    """The parsed marker of ``target`` (see :func:`marker_path`), or None if absent or unreadable."""
    try:
        return json.loads(marker_path(target).read_text())
    except (OSError, ValueError):
        return None


def check_stage(target: str | Path, name: str, conf: Any, *, overwrite: bool = False,
                restart: bool = True) -> StageState:
    """Decide whether stage ``name`` writing ``target`` must run for ``conf``.

    Raises :class:`StageConfigError` when ``target`` holds the same stage finished with a
    different config and ``overwrite`` is false. A stage that never finished is started again
    with the new config (nothing finished is lost; a failed run, such as SfM on too few photos,
    is retried with the inputs the user fixed), unless ``restart`` is false (a long run that
    resumes from checkpoints refuses a changed config instead). With ``overwrite`` or on such a restart the old
    marker is removed, so a kill during the rerun cannot leave a marker that vouches for mixed outputs.
    """
    path = marker_path(target)
    marker = read_marker(path)
    if marker is None:
        return StageState(False, None)
    if marker.get("stage") == name and marker.get("config_hash") == config_hash(conf):
        return StageState(bool(marker.get("complete")), marker)
    if overwrite:
        path.unlink(missing_ok=True)
        return StageState(False, None)
    if restart and marker.get("stage") == name and not marker.get("complete"):
        path.unlink(missing_ok=True)
        return StageState(False, None, restarted=True)
    if marker.get("stage") != name:
        raise StageConfigError(
            f"this folder holds the '{marker.get('stage')}' stage, not '{name}'",
            path.parent, "choose another output folder, or pass --overwrite to replace it",
        )
    keys = changed_keys(marker.get("config", {}), to_dict(conf))
    raise StageConfigError(
        f"the '{name}' stage here was made with other options "
        f"(changed: {', '.join(option_name(k) for k in keys) or 'unknown'})",
        path.parent, "pass --overwrite to redo it with the new options, or choose another output folder",
    )


def option_name(key: str) -> str:
    """The command-line flag of a dotted config key (``fusion.min_views`` -> ``--min-views``)."""
    return "--" + key.rsplit(".", 1)[-1].replace("_", "-")


def write_marker(target: str | Path, name: str, conf: Any, *, inputs: Mapping[str, Any] | None = None,
                 summary: Any = None, complete: bool = True) -> Path:
    """Write the marker of ``target`` atomically. Call it after every output of the stage is on
    disk; ``summary`` is the stage's summary dataclass (or a mapping)."""
    data = {
        "stage": name,
        "version": __version__,
        "config": to_dict(conf),
        "config_hash": config_hash(conf),
        "inputs": {k: str(v) for k, v in (inputs or {}).items()},
        "summary": to_dict(summary if summary is not None else {}),
        "complete": complete,
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    return write_json_atomic(marker_path(target), data)


# ----------------------------------------------------------------------------- progress


@dataclass(frozen=True)
class Event:
    """One progress report of a stage; the CLI turns a stream of them into bars and lines.

    ``kind`` is one of:

    * ``"start"``: a loop over ``total`` items begins (``name``: what is counted, e.g. "views");
    * ``"item"``: one item finished; ``name`` is the item, ``status`` done / reused / skipped /
      failed, ``info`` what to show beside it (``seconds``, ``points``, ``reason``, ...);
    * ``"step"``: a named step (``name``) changes ``status``: begin / running (one more of its
      ``total`` items ``done``) / end / failed / interrupted (Ctrl-C or a stopping signal);
    * ``"message"``: a warning or note (``status`` warning / info, the text in ``name``);
    * ``"end"``: the stage finished (``info["summary"]``: its summary dataclass).
    """

    stage: str
    kind: str
    name: str = ""
    status: str = ""
    total: int | None = None
    done: int | None = None
    info: Mapping[str, Any] = field(default_factory=dict)


Progress = Callable[[Event], None]
"""The type of every stage's ``progress`` argument."""


def emit(progress: Progress | None, stage: str, kind: str, name: str = "", status: str = "", **info: Any) -> None:
    """Send ``Event(stage, kind, name, status, ...)`` to ``progress`` when there is one;
    ``total`` and ``done`` keyword arguments go to those fields, the rest into ``info``."""
    if progress is not None:
        total, done = info.pop("total", None), info.pop("done", None)
        progress(Event(stage, kind, name, status, total, done, info))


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
        """End the open step (``status`` end, failed or interrupted), if any."""
        if self._open is not None:
            self.times.append((self._open[0], round(time.perf_counter() - self._open[1], 3)))
            self._emit(status)
            self._open = None

    def __enter__(self) -> "Steps":
        return self

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        if exc_type is None:
            self.end("end")
        else:
            self.end("interrupted" if issubclass(exc_type, KeyboardInterrupt) else "failed")
