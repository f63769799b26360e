"""Driving pycolmap: the only module that calls pycolmap's SfM.

The steps, in the order :func:`colmap_steps` runs them:

1. :func:`extract_features` - SIFT into the COLMAP database. COLMAP skips images whose
   keypoints and descriptors are already in the database, so an interrupted extraction resumes
   where it stopped. An EXIF focal length becomes the camera's focal-length prior; photos
   whose EXIF names the same camera, focal length and size share one camera, others get one
   camera each (COLMAP's AUTO mode) unless ``single_camera``.
2. :func:`match_features` - exhaustive or sequential matching plus geometric verification
   (pairs already matched in the database are skipped too).
3. :func:`build_model` - incremental or global mapping; the model that registers the most
   images is kept. When some images fail to register, incremental mapping is retried once with
   relaxed registration thresholds and the better model is kept.
4. :func:`undistort` - a standard COLMAP dense workspace (``images/``, ``sparse/``, ``stereo/``)
   with PINHOLE cameras, which COLMAP's own MVS tools and ours both read.

pycolmap's calls are long and their native threads ignore Ctrl-C, so the stage runs
:func:`colmap_steps` (and the importer :func:`undistort_job`) under
:func:`mvsrecon.utils.isolated.run_isolated`; :func:`colmap_log` sends COLMAP's log to a file.
"""
from __future__ import annotations

import contextlib
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from ..errors import InputError, SfMError
from ..utils.lazy import import_pycolmap
from .config import SfMConfig
from .intake import ImageSet, name_list

UNDISTORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
"""Camera models without lens distortion; every other model is undistorted before MVS."""


@contextlib.contextmanager
def colmap_log(log_dir: str | Path) -> Iterator[Path]:
    """Send COLMAP's log to ``log_dir/colmap.log.<time>`` instead of the terminal.

    glog keeps writing to that file after the block (it cannot be pointed back to no file);
    only the terminal settings are restored.
    """
    pycolmap = import_pycolmap()
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    logging = pycolmap.logging
    old = logging.alsologtostderr, logging.stderrthreshold
    logging.alsologtostderr = False
    logging.stderrthreshold = logging.FATAL
    logging.set_log_destination(logging.INFO, str(log_dir.resolve() / "colmap.log."))
    logging.set_log_destination(logging.WARNING, "")
    logging.set_log_destination(logging.ERROR, "")
    try:
        yield log_dir
    finally:
        logging.alsologtostderr, logging.stderrthreshold = old


# ----------------------------------------------------------------------------- features


def repair_database(database: str | Path) -> list[str]:
    """Remove what a killed extraction leaves half-written in a COLMAP database.

    COLMAP's image reader runs ahead of the feature writer and writes each photo's camera and
    rig first, so a kill leaves cameras and rigs of photos the database does not have (a resumed
    extraction makes new ones, and the model would carry the orphans), and possibly a photo
    without features. This deletes photos without keypoints or descriptors, then the frames,
    cameras and rigs no photo uses. Returns the names of the photos removed.
    """
    import sqlite3  # noqa: PLC0415

    database = Path(database)
    if not database.is_file():
        return []
    con = sqlite3.connect(database)
    try:
        with con:
            tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            if not {"images", "cameras", "keypoints", "descriptors"} <= tables:
                return []
            rows = con.execute("SELECT image_id, name FROM images WHERE image_id NOT IN "
                               "(SELECT image_id FROM keypoints) OR image_id NOT IN "
                               "(SELECT image_id FROM descriptors)").fetchall()
            for table in ("keypoints", "descriptors", "images"):
                con.executemany(f"DELETE FROM {table} WHERE image_id = ?", [(i,) for i, _ in rows])
            for table in {"matches", "two_view_geometries"} & tables:  # pair_id = id1 * 2^31-1 + id2
                con.executemany(f"DELETE FROM {table} WHERE pair_id / 2147483647 = ? OR pair_id % 2147483647 = ?",
                                [(i, i) for i, _ in rows])
            if {"frames", "frame_data"} <= tables:
                con.execute("DELETE FROM frame_data WHERE sensor_type = 0 AND data_id NOT IN "
                            "(SELECT image_id FROM images)")  # sensor type 0: camera
                con.execute("DELETE FROM frames WHERE frame_id NOT IN (SELECT frame_id FROM frame_data)")
            con.execute("DELETE FROM cameras WHERE camera_id NOT IN (SELECT camera_id FROM images)")
            if {"rigs", "rig_sensors", "frames"} <= tables:
                con.execute("DELETE FROM rig_sensors WHERE rig_id NOT IN (SELECT rig_id FROM frames)")
                con.execute("DELETE FROM rigs WHERE rig_id NOT IN (SELECT rig_id FROM frames)")
    finally:
        con.close()
    return [name for _, name in rows]


def extract_features(database: str | Path, images: ImageSet, conf: SfMConfig) -> None:
    """SIFT features of every image of ``images`` into ``database``.

    Resumes a partial database: images whose features are there are skipped (COLMAP's own
    check), after :func:`repair_database` removed what an interruption left half-written.
    """
    pycolmap = import_pycolmap()
    repair_database(database)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = conf.camera_model
    if conf.camera_params:
        reader.camera_params = conf.camera_params
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = conf.pycolmap_threads
    extraction.max_image_size = conf.max_image_size
    extraction.sift.max_num_features = conf.max_num_features
    mode = pycolmap.CameraMode.SINGLE if conf.single_camera else pycolmap.CameraMode.AUTO
    if conf.single_camera and len(set(images.sizes.values())) > 1:
        by_size: dict[tuple[int, int], list[str]] = {}
        for name, size in images.sizes.items():
            by_size.setdefault(size, []).append(name)
        listing = "; ".join(f"{w}x{h}: {len(n)} (e.g. {n[0]})" for (w, h), n in by_size.items())
        raise InputError(f"--single-camera needs photos of one size, found {listing}", images.source,
                         "drop --single-camera, or remove the photos of the other sizes")
    pycolmap.extract_features(Path(database), images.folder, image_names=list(images.names),
                              camera_mode=mode, reader_options=reader, extraction_options=extraction,
                              device=pycolmap.Device.cpu)


def match_features(database: str | Path, conf: SfMConfig) -> None:
    """Match the database's images (exhaustive or sequential) and verify the pairs geometrically."""
    pycolmap = import_pycolmap()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = conf.pycolmap_threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = conf.seed
    if conf.matcher == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = conf.sequential_overlap
        pairing.num_threads = conf.pycolmap_threads
        pycolmap.match_sequential(Path(database), matching_options=matching, pairing_options=pairing,
                                  verification_options=verification, device=pycolmap.Device.cpu)
    else:
        pycolmap.match_exhaustive(Path(database), matching_options=matching,
                                  verification_options=verification, device=pycolmap.Device.cpu)


@dataclass
class DatabaseReport:
    """What the database holds after extraction and matching."""

    num_features: dict[str, int]
    """Keypoints per image name (images missing from the database are absent)."""
    cameras_with_prior: int
    """Cameras whose focal length came from EXIF."""
    num_cameras: int
    verified_pairs: list[tuple[str, str, int]]
    """(name, name, inlier matches) of the geometrically verified image pairs."""

    @property
    def connected(self) -> set[str]:
        """Images that share verified matches with at least one other image."""
        return {a for a, _, _ in self.verified_pairs} | {b for _, b, _ in self.verified_pairs}


def read_database_report(database: str | Path) -> DatabaseReport:
    """Summarise the features, cameras and verified pairs of a COLMAP database."""
    pycolmap = import_pycolmap()
    db = pycolmap.Database.open(str(database))
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        num_features = {name: int(db.num_keypoints_for_image(i)) if db.exists_keypoints(i) else 0
                        for i, name in names.items()}
        cameras = db.read_all_cameras()
        prior = sum(bool(c.has_prior_focal_length) for c in cameras)
        pair_ids, geometries = db.read_two_view_geometries()
        good = {pycolmap.TwoViewGeometryConfiguration.__members__[n] for n in
                ("CALIBRATED", "UNCALIBRATED", "PLANAR", "PANORAMIC", "PLANAR_OR_PANORAMIC", "MULTIPLE")}
        pairs = []
        for pair_id, geom in zip(pair_ids, geometries):
            if geom.config not in good or len(geom.inlier_matches) == 0:
                continue
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            if a in names and b in names:
                pairs.append((names[a], names[b], int(len(geom.inlier_matches))))
    finally:
        db.close()
    return DatabaseReport(num_features, prior, len(cameras), sorted(pairs))


# ----------------------------------------------------------------------------- mapping


@dataclass
class MappingResult:
    """The model :func:`build_model` kept, and how it was chosen."""

    reconstruction: Any
    """The kept ``pycolmap.Reconstruction``."""
    num_models: int
    """How many models the mapper produced (disconnected groups of photos give several)."""
    attempts: list[dict] = field(default_factory=list)
    """One entry per mapping run: options used, registered images of its largest model."""


def _size(rec: Any) -> tuple[int, int]:
    return rec.num_reg_images(), rec.num_points3D()


def build_model(database: str | Path, image_dir: str | Path, work_dir: str | Path, conf: SfMConfig,
                *, num_images: int) -> MappingResult:
    """Map the matched database into models under ``work_dir``; keep the one with the most images.

    Raises SfMError (saying which images matched) when no model of at least two images results.
    """
    pycolmap = import_pycolmap()
    attempts: list[dict] = []
    best, num_models = None, 0

    def options(kind: Any) -> Any:
        opts = kind()
        opts.num_threads, opts.random_seed, opts.min_model_size = conf.pycolmap_threads, conf.seed, 2
        return opts

    def run(mapping: Callable, opts: Any, folder: str, label: str) -> None:
        nonlocal best, num_models
        out = Path(work_dir) / folder
        out.mkdir(parents=True, exist_ok=True)
        models = mapping(Path(database), Path(image_dir), out, options=opts)
        rec = max(models.values(), key=_size, default=None)
        attempts.append({"mapper": label, "models": len(models),
                         "registered": 0 if rec is None else int(rec.num_reg_images())})
        if rec is not None and (best is None or _size(rec) > _size(best)):
            best, num_models = rec, len(models)

    if conf.mapper == "global":
        run(pycolmap.global_mapping, options(pycolmap.GlobalPipelineOptions), "global", "global")
    else:
        run(pycolmap.incremental_mapping, options(pycolmap.IncrementalPipelineOptions), "incremental", "incremental")
        if conf.relaxed_retry and best is not None and best.num_reg_images() < num_images:
            relaxed = options(pycolmap.IncrementalPipelineOptions)
            relaxed.mapper.abs_pose_min_num_inliers = 15
            relaxed.mapper.abs_pose_min_inlier_ratio = 0.1
            run(pycolmap.incremental_mapping, relaxed, "incremental_relaxed", "incremental (relaxed)")
    if best is None or best.num_reg_images() < 2:
        raise no_model_error(read_database_report(database), num_images, Path(database).parent)
    return MappingResult(best, num_models, attempts)


def no_model_error(report: DatabaseReport, num_images: int, where: Path) -> SfMError:
    """The SfMError for "no model could be built", explaining what did and did not match."""
    lonely = sorted(set(report.num_features) - report.connected)
    pairs = sorted(report.verified_pairs, key=lambda p: -p[2])
    lines = [f"no 3D model could be built from the {num_images} photos: "
             f"{len(report.verified_pairs)} image pair(s) share verified matches"]
    if pairs:
        shown = ", ".join(f"{a}-{b} ({n} matches)" for a, b, n in pairs[:8])
        lines.append(f"matched pairs: {shown}" + (" ..." if len(pairs) > 8 else ""))
        lines.append("but no pair had enough matches with a wide enough baseline to start a model")
    if lonely:
        lines.append(f"photos that match no other photo: {name_list(lonely)}")
    lines.append("registered images: none")
    return SfMError("\n  ".join(lines), where,
                    "the photos must overlap: take them from nearby positions around the object "
                    "(about 60-80% overlap between neighbours), with texture and sharp focus")


def model_stats(rec: Any, names: list[str]) -> dict:
    """Registered / unregistered images, points, reprojection error and track length of a model."""
    registered = sorted(rec.image(i).name for i in rec.reg_image_ids())
    return {
        "images": len(names),
        "registered": len(registered),
        "unregistered_names": sorted(set(names) - set(registered)),
        "points": int(rec.num_points3D()),
        "mean_reprojection_error": float(rec.compute_mean_reprojection_error()),
        "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
        "cameras": int(rec.num_cameras()),
    }


def write_model(rec: Any, path: str | Path) -> Path:
    """Write a reconstruction as a COLMAP binary model into ``path`` (created)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(path))
    return path


# ----------------------------------------------------------------------------- undistortion


def undistort(sparse_dir: str | Path, image_dir: str | Path, out_dir: str | Path, *,
              max_image_size: int = -1, num_threads: int = -1) -> Path:
    """Undistort a model's registered images into a COLMAP dense workspace at ``out_dir``.

    ``out_dir`` gets ``images/`` (undistorted photos), ``sparse/`` (PINHOLE cameras) and
    ``stereo/`` (COLMAP's patch-match config files and empty map folders).
    """
    pycolmap = import_pycolmap()
    options = pycolmap.UndistortCameraOptions()
    options.max_image_size = max_image_size
    pycolmap.undistort_images(Path(out_dir), Path(sparse_dir), Path(image_dir), output_type="COLMAP",
                              undistort_options=options, num_threads=num_threads)
    return Path(out_dir)


def needs_undistortion(rec: Any) -> list[str]:
    """Names of the camera models in ``rec`` that carry lens distortion (empty when pinhole only)."""
    return sorted({c.model_name for c in rec.cameras.values() if c.model_name not in UNDISTORTED_MODELS})


# ----------------------------------------------------------------------------- the child-process jobs


def colmap_steps(out: str | Path, images: ImageSet, conf: SfMConfig, *, emit: Callable[..., None]) -> dict:
    """Steps 1-4 (module docstring) for the SfM stage, meant to run under ``run_isolated``.

    Writes ``out/database.db``, the kept model to ``out/.sparse.tmp`` and the dense workspace
    to ``out/.dense.tmp`` (the stage renames them when it accepts them), COLMAP's log to
    ``out/logs``. Emits ``(step, "begin")`` and ``(step, "end")`` for each step. Returns the
    summary fields it knows, plus ``features`` (keypoints per image) and ``num_cameras`` (JSON values).
    """
    out = Path(out)
    database = out / "database.db"
    with colmap_log(out / "logs"):
        emit("extracting features", "begin")
        extract_features(database, images, conf)
        emit("extracting features", "end")
        features = read_database_report(database).num_features

        emit("matching", "begin")
        match_features(database, conf)
        emit("matching", "end")

        mapping_step = f"mapping ({conf.mapper})"
        emit(mapping_step, "begin")
        mapping = build_model(database, images.folder, out / ".mapping", conf, num_images=len(images.names))
        write_model(mapping.reconstruction, out / ".sparse.tmp")
        stats = model_stats(mapping.reconstruction, images.names)
        shutil.rmtree(out / ".mapping", ignore_errors=True)
        emit(mapping_step, "end")

        emit("undistorting", "begin")
        undistort(out / ".sparse.tmp", images.folder, out / ".dense.tmp",
                  max_image_size=conf.undistort_max_image_size, num_threads=conf.pycolmap_threads)
        emit("undistorting", "end")
        report = read_database_report(database)
    pycolmap = import_pycolmap()
    return {**stats, "verified_pairs": len(report.verified_pairs), "cameras_with_exif_focal": report.cameras_with_prior,
            "mapping_attempts": mapping.attempts, "models": mapping.num_models,
            "versions": {"pycolmap": pycolmap.__version__, "colmap": str(pycolmap.COLMAP_version),
                         "colmap_build": str(pycolmap.COLMAP_build)},
            "features": features, "num_cameras": report.num_cameras}


def undistort_job(sparse_dir: str | Path, image_dir: str | Path, out_dir: str | Path, *,
                  emit: Callable[..., None], num_threads: int = -1) -> str:
    """:func:`undistort` for ``run_isolated`` (Ctrl-C safe; ``emit`` unused); COLMAP's log in ``out_dir/logs``."""
    out_dir = Path(out_dir)
    with colmap_log(out_dir / "logs"):
        undistort(sparse_dir, image_dir, out_dir, num_threads=num_threads)
    return str(out_dir)
