"""The SfM stage and the scene-preparation stage.

``run_sfm(conf, images, out)`` turns a folder of photos into::

    out/
      database.db        COLMAP database (features, matches): reused to resume
      sparse/            the kept model, COLMAP binary (distorted cameras)
      dense/             COLMAP dense workspace: images/ (undistorted), sparse/ (PINHOLE), stereo/
      logs/              COLMAP's log files
      stage.json         the marker: config, its hash, inputs, versions, summary (written last)

``run_prepare(conf, workspace, out)`` reads any workspace the importer accepts (an SfM stage
folder like the one above included), computes per-view depth ranges and source views, and
writes the scene in MVSNet format (``cams/``, ``pair.txt``, ``images/``, ``names.json``) plus
``stage.json`` whose summary lists every view's depth range.

Resume: ``stage.json`` is written with ``complete: false`` before any work, so a rerun with
the same config resumes (COLMAP skips images and pairs already in the database) and a rerun
with another config is refused until ``--overwrite``. ``sparse/`` and ``dense/`` appear by
renaming finished temporary folders, and a rerun of an unfinished stage deletes any left over.
"""
from __future__ import annotations

import contextlib
import shutil
import time
from pathlib import Path
from typing import Any, Iterator

from rich.console import Console
from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.table import Table
from rich.text import Text

from .. import sfm
from ..config import to_dict
from ..errors import InputError, StageConfigError, WorkspaceError
from ..io.images import is_image_file
from ..scene.prepare import PrepareConfig, prepare_scene
from ..stage import MARKER, check_stage, read_marker, write_marker

SFM_STAGE = "sfm"
PREPARE_STAGE = "prepare"
_SFM_OUTPUTS = ("database.db", "sparse", "dense", "logs", "images_upright", ".mapping", ".sparse.tmp", ".dense.tmp")


# ----------------------------------------------------------------------------- progress


class _StatusColumn(SpinnerColumn):
    """A spinner while a step runs, then a green tick, or a red cross for a failed step."""

    def render(self, task):  # noqa: ANN001
        if task.fields.get("failed"):
            return Text("✗", style="red")
        return super().render(task)


class Steps:
    """A rich progress display with one line per step: spinner, elapsed time, then a tick.

    ``with steps.step("matching"):`` for an opaque step, ``with steps.step("checking images",
    total=n) as advance:`` for a loop (call ``advance()`` per item); :meth:`start` and
    :meth:`finish` do the same for steps reported as events by another process. ``times``
    collects the seconds each step took, in order.
    """

    def __init__(self, console: Console | None = None):
        self.console = console or Console(stderr=True)
        self.times: dict[str, float] = {}
        self.progress = Progress(_StatusColumn(finished_text=Text("✓", style="green")),
                                 TextColumn("{task.description}"),
                                 BarColumn(), TextColumn("{task.fields[count]}"), TimeElapsedColumn(),
                                 console=self.console, transient=False)
        self._open: tuple[Any, str, float, int | None] | None = None
        self._done = 0

    def __enter__(self) -> "Steps":
        self.progress.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._open is not None:
            self.finish(failed=True)
        self.progress.stop()

    def start(self, name: str, total: int | None = None) -> None:
        """Begin step ``name`` (finishing any open one)."""
        if self._open is not None:
            self.finish()
        task = self.progress.add_task(name, total=total, count=f"0/{total}" if total else "", failed=False)
        self._open, self._done = (task, name, time.perf_counter(), total), 0

    def advance(self, *_: Any) -> None:
        """One more item of the open step done."""
        if self._open is not None:
            task, _, _, total = self._open
            self._done += 1
            self.progress.update(task, advance=1, count=f"{self._done}/{total}" if total else "")

    def finish(self, failed: bool = False) -> None:
        """End the open step: a tick, or a red cross when it ``failed``."""
        if self._open is None:
            return
        task, name, start, total = self._open
        self._open = None
        self.times[name] = round(time.perf_counter() - start, 3)
        if failed:
            self.progress.update(task, description=f"[red]{name}[/]", failed=True)
            self.progress.stop_task(task)
        else:
            self.progress.update(task, total=total or 1, completed=total or 1)

    @contextlib.contextmanager
    def step(self, name: str, total: int | None = None) -> Iterator[Any]:
        self.start(name, total)
        try:
            yield self.advance
        except BaseException:
            self.finish(failed=True)
            raise
        self.finish()


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


# ----------------------------------------------------------------------------- sfm stage


def _sfm_stage_config(conf: sfm.SfMConfig, images: Path) -> dict:
    """What identifies the stage's outputs: the hashed options plus the photos' fingerprint."""
    return {**sfm.hashed_config(conf), "input_images": sfm.images_fingerprint(images)}


def run_sfm(conf: sfm.SfMConfig, images: str | Path, out: str | Path, *, overwrite: bool = False,
            console: Console | None = None) -> Path:
    """Structure from motion on the photos in ``images``; returns ``out`` (layout: module docstring).

    Skips when ``out`` holds a finished run with the same config and photos; resumes an
    unfinished one; raises StageConfigError when the config or photos changed (unless
    ``overwrite``), InputError for unusable photo folders, SfMError when no model results.
    """
    conf.validate()
    images, out = Path(images), Path(out)
    stage_conf = _sfm_stage_config(conf, images)  # InputError when images is missing or empty
    state = check_stage(out, SFM_STAGE, stage_conf, overwrite=overwrite)
    if state.done and (out / "dense" / "sparse").is_dir() and (out / "sparse").is_dir():
        return out
    if state.previous is None:
        leftovers = [n for n in _SFM_OUTPUTS if (out / n).exists()]
        if leftovers and not overwrite:
            raise StageConfigError(f"the folder holds SfM outputs ({', '.join(leftovers)}) without a "
                                   "stage marker, so their config is unknown", out,
                                   "pass --overwrite to replace them, or choose another output folder")
        for n in leftovers:
            _remove(out / n)
    # an unfinished run: keep the database (resume), drop every later output
    for n in ("sparse", "dense", ".mapping", ".sparse.tmp", ".dense.tmp"):
        _remove(out / n)
    out.mkdir(parents=True, exist_ok=True)
    inputs = {"images": images.resolve()}
    write_marker(out, SFM_STAGE, stage_conf, inputs=inputs, complete=False)

    warnings: list[str] = []
    mapping_step = f"mapping ({conf.mapper})"
    with Steps(console) as steps:
        files = [p for p in images.iterdir() if p.is_file()]
        n_files = len(files)
        with steps.step("checking images", total=sum(map(is_image_file, files))) as advance:
            image_set = sfm.collect_images(images, out, on_image=advance)
        warnings += _input_warnings(images, image_set)
        if image_set.rotated:
            warnings.append(f"{len(image_set.rotated)} photo(s) with an EXIF rotation were written upright "
                            f"into {out / 'images_upright'} (COLMAP ignores EXIF orientation)")
        if conf.matcher == "exhaustive" and len(image_set.names) > sfm.EXHAUSTIVE_WARN_IMAGES:
            warnings.append(f"exhaustive matching of {len(image_set.names)} photos compares every pair; "
                            "for video frames --matcher sequential is much faster")

        def on_event(kind: str, step: str) -> None:
            if kind == "start":
                steps.start(mapping_step if step == "mapping" else step)
            else:
                steps.finish()

        result = sfm.run_isolated(sfm.colmap_steps, out, image_set, conf, on_event=on_event,
                                  stderr_file=out / "logs" / "pycolmap.stderr")

    featureless = [n for n in image_set.names if result["features"].get(n, 0) == 0]
    if featureless:
        warnings.append(f"no features found in {len(featureless)} photo(s): {sfm._name_list(featureless)}")
    stats = result["stats"]
    if stats["unregistered_names"]:
        warnings.append(f"{len(stats['unregistered_names'])} of {stats['images']} photos did not register: "
                        f"{sfm._name_list(stats['unregistered_names'])}")
    if result["num_models"] > 1:
        warnings.append(f"the photos form {result['num_models']} separate models; kept the largest "
                        f"({stats['registered']} photos)")
    (out / ".sparse.tmp").rename(out / "sparse")
    (out / ".dense.tmp").rename(out / "dense")

    summary = {
        **stats,
        "files": n_files,
        "skipped": [{"name": n, "reason": r} for n, r in image_set.skipped],
        "duplicates": [{"name": n, "identical_to": o} for n, o in image_set.duplicates],
        "rotated": image_set.rotated,
        "verified_pairs": result["verified_pairs"],
        "cameras_with_exif_focal": result["cameras_with_prior"],
        "mapping_attempts": result["attempts"],
        "models": result["num_models"],
        "times": [[step, seconds] for step, seconds in steps.times.items()],
        "warnings": warnings,
        "hints": _camera_hints(conf, image_set, result),
        "dense": str(out / "dense"),
        "versions": result["versions"],
    }
    write_marker(out, SFM_STAGE, stage_conf, inputs=inputs, summary=summary, complete=True)
    return out


def _input_warnings(images: Path, image_set: sfm.ImageSet) -> list[str]:
    """One line per kind of file left out: other files (grouped), unreadable photos, duplicates."""
    from ..io.images import IMAGE_EXTENSIONS  # noqa: PLC0415

    warnings = []
    others = [n for n, r in image_set.skipped if r == sfm.NOT_AN_IMAGE]
    if others:
        warnings.append(f"skipped {len(others)} file(s) that are not photos mvsrecon reads: "
                        f"{sfm._name_list(others, 6)} (supported: {', '.join(IMAGE_EXTENSIONS)})")
    warnings += [f"skipped {n}: {r}" for n, r in image_set.skipped if r != sfm.NOT_AN_IMAGE]
    warnings += [f"skipped {n}: identical to {o}" for n, o in image_set.duplicates]
    folders = sorted(p.name for p in images.iterdir() if p.is_dir() and not p.name.startswith("."))
    if folders:
        warnings.append(f"sub-folders are not searched for photos: {sfm._name_list(folders, 6)}")
    return warnings


def _camera_hints(conf: sfm.SfMConfig, image_set: sfm.ImageSet, result: dict) -> list[str]:
    """Advice on the camera options, from what the photos and their EXIF say."""
    hints = []
    one_size = len(set(image_set.sizes.values())) == 1
    if not conf.single_camera and result["num_cameras"] > 1 and result["cameras_with_prior"] == 0 and one_size:
        hints.append(f"the {len(image_set.names)} photos share one size and have no EXIF focal length: if one "
                     "camera with a fixed zoom took them, --single-camera gives more accurate poses")
        if conf.mapper == "global":
            hints.append("global mapping with one unknown focal length per photo can fail silently: "
                         "prefer --single-camera or --mapper incremental")
    return hints


def sfm_summary_table(summary: dict) -> Table:
    """A rich table of an SfM stage summary (``stage.json``'s ``summary``)."""
    table = Table(title="structure from motion", show_header=False)
    table.add_column("", style="bold")
    table.add_column("")
    table.add_row("images", f"{summary.get('images', 0)} used of {summary.get('files', 0)} files")
    table.add_row("registered", f"{summary.get('registered', 0)} / {summary.get('images', 0)}")
    table.add_row("3D points", str(summary.get("points", 0)))
    table.add_row("mean reprojection error", f"{summary.get('mean_reprojection_error', 0.0):.3f} px")
    table.add_row("mean track length", f"{summary.get('mean_track_length', 0.0):.2f}")
    table.add_row("verified image pairs", str(summary.get("verified_pairs", 0)))
    for step, seconds in summary.get("times", []):
        table.add_row(f"time: {step}", f"{seconds:.1f} s")
    if summary.get("dense"):
        table.add_row("dense workspace", summary["dense"])
    return table


# ----------------------------------------------------------------------------- prepare stage


def run_prepare(conf: PrepareConfig, workspace: str | Path, out: str | Path, *, overwrite: bool = False,
                console: Console | None = None) -> Path:
    """Depth ranges and source views of ``workspace``'s views, written in MVSNet format to ``out``.

    ``workspace`` is anything :func:`mvsrecon.scene.importer.import_workspace` accepts: an SfM
    stage folder, a COLMAP dense workspace, a COLMAP sparse model with its images, or an MVSNet
    folder. Returns ``out``, which :func:`mvsrecon.io.mvsnet.load_mvsnet_scene` reads.
    """
    from ..io.mvsnet import save_mvsnet_scene  # noqa: PLC0415
    from ..scene.importer import find_workspace, import_workspace, workspace_fingerprint  # noqa: PLC0415

    conf.validate()
    workspace, out = Path(workspace), Path(out)
    ws = find_workspace(workspace)
    kind, root = ws.kind, ws.root
    if out.resolve() == root.resolve():
        raise InputError("the prepared scene cannot be written into the workspace it is read from", out,
                         "choose another output folder")
    stage_conf = {**to_dict(conf), "input_workspace": workspace_fingerprint(ws)}
    state = check_stage(out, PREPARE_STAGE, stage_conf, overwrite=overwrite)
    if state.done and (out / "pair.txt").is_file():
        return out
    for n in ("cams", "images", "pair.txt", "names.json"):
        _remove(out / n)
    out.mkdir(parents=True, exist_ok=True)
    inputs = {"workspace": root.resolve(), "kind": kind}
    write_marker(out, PREPARE_STAGE, stage_conf, inputs=inputs, complete=False)

    with Steps(console) as steps:
        with steps.step(f"reading workspace ({kind})"):
            scene = import_workspace(workspace)
        with steps.step("depth ranges and view selection"):
            report = prepare_scene(scene, conf)
        with steps.step("writing MVSNet scene", total=len(scene.views)) as advance:
            def track(seq, description=""):
                for item in seq:
                    yield item
                    advance()

            save_mvsnet_scene(scene, out, depth_num=conf.depth_num, progress=track)
    summary = {**report.to_dict(), "times": [[step, seconds] for step, seconds in steps.times.items()]}
    write_marker(out, PREPARE_STAGE, stage_conf, inputs=inputs, summary=summary, complete=True)
    return out


def prepare_summary_table(summary: dict) -> Table:
    """A rich table of a prepare stage summary."""
    table = Table(title="scene preparation", show_header=False)
    table.add_column("", style="bold")
    table.add_column("")
    views = summary.get("views", [])
    table.add_row("views", str(len(views)))
    if views:
        nears = [v["near"] for v in views]
        fars = [v["far"] for v in views]
        table.add_row("depth range", f"near {min(nears):.4g} .. far {max(fars):.4g}")
        counts = [len(v["sources"]) for v in views]
        table.add_row("source views", f"{min(counts)} .. {max(counts)} per view")
    table.add_row("fallback ranges", str(sum(1 for v in views if v.get("range_from") != "own points")))
    for step, seconds in summary.get("times", []):
        table.add_row(f"time: {step}", f"{seconds:.1f} s")
    return table


def stage_summary(out: str | Path) -> dict:
    """The summary stored in ``out/stage.json`` (empty when absent)."""
    marker = read_marker(out)
    if marker is None:
        raise WorkspaceError(f"no {MARKER} in this folder", out)
    return marker.get("summary", {})
