"""The scene-preparation stage: depth ranges and source views of a workspace, cached and hashed.

``run_prepare(conf, workspace, out)`` reads any workspace the importer accepts, prepares it
(:func:`mvsrecon.scene.prepare.prepare_scene`) and writes it in MVSNet format (``cams/``,
``pair.txt``, ``images/``, ``names.json``) plus ``stage.json``. The hash covers the options and
the workspace's model files, so a redone reconstruction is prepared again.
"""
from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config import to_dict
from ..errors import InputError
from ..stage import Progress, Steps, check_stage, emit, write_marker
from .importer import find_workspace, import_workspace, workspace_fingerprint
from .mvsnet import save_mvsnet_scene
from .prepare import PrepareConfig, prepare_scene

STAGE = "prepare"


@dataclass
class PrepareSummary:
    """What scene preparation found (also the ``summary`` of its ``stage.json``): the fields of
    :class:`~mvsrecon.scene.prepare.PrepareReport`, and ``times``, (step, seconds) of each step."""

    views: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    pairs_scored: int = 0
    times: list[tuple[str, float]] = field(default_factory=list)


def stage_config(conf: PrepareConfig, ws) -> dict[str, Any]:
    """What the prepare stage hashes: its options and the fingerprint of the workspace's model files."""
    return {**to_dict(conf), "input_workspace": workspace_fingerprint(ws)}


def run_prepare(conf: PrepareConfig, workspace: str | Path, out: str | Path, *, overwrite: bool = False,
                progress: Progress | None = None) -> PrepareSummary:
    """Depth ranges and source views of ``workspace``'s views, written in MVSNet format to ``out``.

    ``workspace`` is anything :func:`mvsrecon.scene.importer.import_workspace` accepts: an SfM
    stage folder, a COLMAP dense workspace, a COLMAP sparse model with its images, or an MVSNet
    folder. ``out`` is what :func:`mvsrecon.io.mvsnet.load_mvsnet_scene` reads.
    """
    conf.validate()
    workspace, out = Path(workspace), Path(out)
    ws = find_workspace(workspace)
    if out.resolve() == ws.root.resolve():
        raise InputError("the prepared scene cannot be written into the workspace it is read from", out,
                         "choose another output folder")
    stage_conf = stage_config(conf, ws)
    state = check_stage(out, STAGE, stage_conf, overwrite=overwrite)
    if state.done and (out / "pair.txt").is_file():
        summary = state.summary(PrepareSummary)
        emit(progress, STAGE, "end", status="skipped", summary=summary)
        return summary
    for name in ("cams", "images"):
        shutil.rmtree(out / name, ignore_errors=True)
    for name in ("pair.txt", "names.json"):
        (out / name).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    inputs = {"workspace": ws.root.resolve(), "kind": ws.kind}
    write_marker(out, STAGE, stage_conf, inputs=inputs, complete=False)

    with Steps(progress, STAGE) as steps:
        steps.begin(f"reading workspace ({ws.kind})")
        scene = import_workspace(workspace)
        steps.begin("depth ranges and view selection")
        report = prepare_scene(scene, conf)
        steps.begin("writing MVSNet scene", total=len(scene.views))
        save_mvsnet_scene(scene, out, depth_num=conf.depth_num, on_view=steps.advance)
    for text in report.warnings:
        emit(progress, STAGE, "message", text, "warning")
    summary = PrepareSummary(views=report.views, warnings=report.warnings, pairs_scored=report.pairs_scored,
                             times=steps.times)
    write_marker(out, STAGE, stage_conf, inputs=inputs, summary=summary, complete=True)
    emit(progress, STAGE, "end", status="done", summary=summary)
    return summary
