"""The ``stage.json`` marker that makes every stage cached and resumable.

A stage folder holds ``stage.json`` with the stage name, its config, the config hash,
its inputs and the mvsrecon version. It is written *last*, after every output, so its
presence means the stage finished. Before a stage runs, :func:`check_stage` compares the
requested config with the one on disk:

* no marker, or a marker with the same config hash but ``complete: false``: run (resume);
* same config and complete: skip;
* different config: :class:`StageConfigError` naming the changed keys, unless ``overwrite``.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from .. import __version__
from ..config import changed_keys, config_hash, to_dict
from ..errors import StageConfigError
from ..io.atomic import write_json_atomic

MARKER = "stage.json"


@dataclass
class StageState:
    """What :func:`check_stage` found: ``done`` (skip) or not, and the marker it read."""

    done: bool
    previous: dict | None


def read_marker(stage_dir: str | Path) -> dict | None:
    """The parsed ``stage.json`` of ``stage_dir``, or None if absent or unreadable."""
    path = Path(stage_dir) / MARKER
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def check_stage(stage_dir: str | Path, name: str, conf: Any, *, overwrite: bool = False) -> StageState:
    """Decide whether stage ``name`` in ``stage_dir`` must run for ``conf``.

    Raises :class:`StageConfigError` when the folder holds the same stage made with a
    different config and ``overwrite`` is false. With ``overwrite`` the old marker is
    removed, so a kill during the rerun cannot leave a marker that vouches for mixed outputs.
    """
    stage_dir = Path(stage_dir)
    marker = read_marker(stage_dir)
    if marker is None:
        return StageState(False, None)
    new = to_dict(conf)
    if marker.get("stage") == name and marker.get("config_hash") == config_hash(conf):
        return StageState(bool(marker.get("complete")), marker)
    if overwrite:
        (stage_dir / MARKER).unlink(missing_ok=True)
        return StageState(False, None)
    if marker.get("stage") != name:
        raise StageConfigError(
            f"this folder holds the '{marker.get('stage')}' stage, not '{name}'",
            stage_dir, "choose another output folder, or pass --overwrite to replace it",
        )
    keys = changed_keys(marker.get("config", {}), new)
    raise StageConfigError(
        f"the '{name}' stage in this folder was made with a different config "
        f"(changed: {', '.join(keys) or 'unknown'})",
        stage_dir, "pass --overwrite to redo it with the new config, or choose another output folder",
    )


def write_marker(stage_dir: str | Path, name: str, conf: Any, *, inputs: Mapping[str, Any] | None = None,
                 summary: Mapping[str, Any] | None = None, complete: bool = True) -> Path:
    """Write ``stage.json`` atomically. Call it after every output of the stage is on disk."""
    data = {
        "stage": name,
        "version": __version__,
        "config": to_dict(conf),
        "config_hash": config_hash(conf),
        "inputs": {k: str(v) for k, v in (inputs or {}).items()},
        "summary": to_dict(dict(summary or {})),
        "complete": complete,
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    return write_json_atomic(Path(stage_dir) / MARKER, data)
