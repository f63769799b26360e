"""The SfM stage: ``run_sfm(conf, images, out)`` turns a folder of photos into::

    out/
      database.db        COLMAP database (features, matches): reused to resume
      sparse/            the kept model, COLMAP binary (distorted cameras)
      dense/             COLMAP dense workspace: images/ (undistorted), sparse/ (PINHOLE), stereo/
      logs/              COLMAP's log files
      stage.json         the marker: config, its hash, inputs, versions, summary (written last)

Resume: ``stage.json`` is written with ``complete: false`` before any work, so a rerun with
the same config resumes (COLMAP skips images and pairs already in the database, and so does
``--executor ray``, :mod:`mvsrecon.sfm.cluster`) and a rerun
with another config is refused until ``--overwrite``. ``sparse/`` and ``dense/`` appear by
renaming finished temporary folders, and a rerun of an unfinished stage deletes any left over.
"""
from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import SfMError, StageConfigError
from ..io.images import is_image_file
from ..stage import Progress, check_stage, emit, write_marker
from ..utils.isolated import run_isolated
from ..utils.ray_cluster import check_cluster
from ..stage import Steps
from .colmap import IMPORT_TMP, PAIRS_FILE, colmap_steps
from .config import AUTO_EXHAUSTIVE_MAX_IMAGES, SfMConfig, hashed_config
from .intake import NOT_AN_IMAGE, SMALL_PHOTO_SIDE, ImageSet, collect_images, images_fingerprint, intake_warnings, name_list
from .pairs import VOCAB_TREE, VOCAB_TREE_KEY

STAGE = "sfm"
EXHAUSTIVE_WARN_IMAGES = 300
"""Above this many images exhaustive matching gets slow (n²/2 pairs): the stage warns."""
_OUTPUTS = ("database.db", IMPORT_TMP, PAIRS_FILE, VOCAB_TREE, VOCAB_TREE_KEY, "sparse", "dense", "logs",
            "images_upright", ".mapping", ".sparse.tmp", ".dense.tmp")


@dataclass
class SfMSummary:
    """What the SfM stage made of the photos (also the ``summary`` of its ``stage.json``)."""

    images: int = 0
    """Usable photos: not other files, unreadable photos or duplicates (``skipped``, ``duplicates``)."""
    registered: int = 0
    unregistered_names: list[str] = field(default_factory=list)
    points: int = 0
    mean_reprojection_error: float = 0.0
    """Pixels."""
    mean_track_length: float = 0.0
    cameras: int = 0
    """Cameras (sets of intrinsics) of the kept model."""
    refined_principal_points: int = 0
    """Cameras whose principal point the final bundle adjustment refined (shared by >= 8 photos)."""
    files: int = 0
    """Files in the photo folder."""
    skipped: list[dict] = field(default_factory=list)
    duplicates: list[dict] = field(default_factory=list)
    rotated: list[str] = field(default_factory=list)
    """Photos written upright (EXIF rotation)."""
    matcher: str = ""
    """The matcher that ran (``auto`` resolved)."""
    planned_pairs: int = 0
    """Image pairs the matcher chose to match; ``verified_pairs`` of them passed geometric verification."""
    verified_pairs: int = 0
    cameras_with_exif_focal: int = 0
    mapping_attempts: list[dict] = field(default_factory=list)
    models: int = 0
    """Models the mapper produced (disconnected groups of photos give several); the largest is kept."""
    extracted: int = 0
    """Photos whose features this run extracted (the others' were in the database already)."""
    matched_pairs: int = 0
    """Image pairs this run matched and verified (the others were in the database already)."""
    workers: dict[str, dict] = field(default_factory=dict)
    """--executor ray: what each Ray worker (node ip:pid) did: {"photos": n, "pairs": m}."""
    times: list[tuple[str, float]] = field(default_factory=list)
    """(step, seconds) of every step, in order."""
    warnings: list[str] = field(default_factory=list)
    hints: list[str] = field(default_factory=list)
    """Advice on the camera options, from what the photos and their EXIF say."""
    dense: str = ""
    """The dense workspace (the next stages' input)."""
    versions: dict[str, str] = field(default_factory=dict)

    @property
    def photos(self) -> int:
        """Photos given: the usable ones, the unreadable ones and the duplicates (not other files)."""
        return self.images + sum(1 for s in self.skipped if s["reason"] != NOT_AN_IMAGE) + len(self.duplicates)

    def registered_text(self) -> str:
        """"7 / 8 photos (1 skipped)": registered of the photos given."""
        left_out = self.photos - self.images
        return f"{self.registered} / {self.photos}" + (f" ({left_out} skipped, see the warnings)" if left_out else "")


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def run_sfm(conf: SfMConfig, images: str | Path, out: str | Path, *, overwrite: bool = False,
            progress: Progress | None = None) -> SfMSummary:
    """Structure from motion on the photos in ``images`` into ``out`` (layout: module docstring).

    Skips when ``out`` holds a finished run with the same config and photos; resumes an
    unfinished one; raises StageConfigError when the config or photos changed (unless
    ``overwrite``), InputError for unusable photo folders, SfMError when no model results.
    """
    conf.validate()
    check_cluster(conf.executor, conf.ray_address)
    images, out = Path(images), Path(out)
    stage_conf = {**hashed_config(conf), "input_images": images_fingerprint(images)}  # InputError: no photos
    state = check_stage(out, STAGE, stage_conf, overwrite=overwrite)
    if state.done and (out / "dense" / "sparse").is_dir() and (out / "sparse").is_dir():
        summary = state.summary(SfMSummary)
        emit(progress, STAGE, "end", status="skipped", summary=summary)
        return summary
    if state.previous is None:
        leftovers = [n for n in _OUTPUTS if (out / n).exists()]
        if leftovers and not (overwrite or state.restarted):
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
    write_marker(out, STAGE, stage_conf, inputs=inputs, complete=False)

    warnings: list[str] = []

    def warn(text: str) -> None:
        warnings.append(text)
        emit(progress, STAGE, "message", text, "warning")

    with Steps(progress, STAGE) as steps:
        files = [p for p in images.iterdir() if p.is_file()]
        steps.begin("checking images", total=sum(map(is_image_file, files)))
        image_set = collect_images(images, out, on_image=steps.advance)
        steps.end()
        for text in intake_warnings(image_set, out):
            warn(text)
        if conf.matcher == "exhaustive" and len(image_set.names) > EXHAUSTIVE_WARN_IMAGES:
            warn(f"exhaustive matching of {len(image_set.names)} photos compares every pair; "
                 f"--matcher vocabtree (the default, auto, above {AUTO_EXHAUSTIVE_MAX_IMAGES} photos) "
                 "matches each with its nearest photos, and sequential suits video frames")
        try:
            facts = run_isolated(colmap_steps, out, image_set, conf, label="pycolmap", error=SfMError,
                                 on_event=lambda name, status: steps.begin(name) if status == "begin" else steps.end(),
                                 stderr_file=out / "logs" / "pycolmap.stderr")
        except SfMError as e:
            w, h = max(image_set.sizes.values(), key=max)
            if max(w, h) < SMALL_PHOTO_SIDE:  # too few features, whatever the overlap
                e.fix = (f"the photos are small (the largest is {w}x{h} px): SIFT finds too few features below "
                         f"about {SMALL_PHOTO_SIDE} px on the longer side; use larger photos")
            raise
    features, num_cameras = facts.pop("features"), facts.pop("num_cameras")

    featureless = [n for n in image_set.names if features.get(n, 0) == 0]
    if featureless:
        warn(f"no features found in {len(featureless)} photo(s): {name_list(featureless)}")
    if facts["unregistered_names"]:
        warn(f"{len(facts['unregistered_names'])} of {facts['images']} photos did not register: "
             f"{name_list(facts['unregistered_names'])}")
    if facts["models"] > 1:
        warn(f"the photos form {facts['models']} separate models; kept the largest ({facts['registered']} photos)")
    (out / ".sparse.tmp").rename(out / "sparse")
    (out / ".dense.tmp").rename(out / "dense")
    summary = SfMSummary(**facts, files=len(files), skipped=[{"name": n, "reason": r} for n, r in image_set.skipped],
                         duplicates=[{"name": n, "identical_to": o} for n, o in image_set.duplicates],
                         rotated=image_set.rotated, times=steps.times, warnings=warnings,
                         hints=_camera_hints(conf, image_set, num_cameras, facts["cameras_with_exif_focal"]),
                         dense=str(out / "dense"))
    write_marker(out, STAGE, stage_conf, inputs=inputs, summary=summary, complete=True)
    emit(progress, STAGE, "end", status="done", summary=summary)
    return summary


def _camera_hints(conf: SfMConfig, image_set: ImageSet, num_cameras: int, with_prior: int) -> list[str]:
    """What was decided about the cameras, and advice on the camera options, from what the photos
    and their EXIF say."""
    hints = []
    if conf.cameras == "auto" and num_cameras == 1 and with_prior == 0 and len(image_set.names) > 1:
        hints.append(f"the {len(image_set.names)} photos share one size and carry no EXIF focal length, so they "
                     "share one camera (--cameras auto): if different cameras or zoom settings took them, "
                     "pass --cameras per-photo")
    if num_cameras > 1 and with_prior == 0 and conf.mapper == "global":
        hints.append("global mapping with one unknown focal length per photo can fail silently: "
                     "prefer --cameras single or --mapper incremental")
    return hints
