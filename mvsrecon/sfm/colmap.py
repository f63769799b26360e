"""Driving pycolmap: the only module that calls pycolmap's SfM (with :mod:`mvsrecon.sfm.cluster`,
which runs the same extraction and matching calls on the workers of a Ray cluster).

The steps, in the order :func:`colmap_steps` runs them:

1. :func:`extract_features` - the photos imported in name order (:func:`import_images`: image
   ids do not depend on thread timing), then SIFT into the COLMAP database. COLMAP skips images
   whose keypoints and descriptors are already in the database, so an interrupted extraction
   resumes where it stopped. An EXIF focal length becomes the camera's focal-length prior; photos
   whose EXIF names the same camera, focal length and size share one camera, others get one
   camera each (COLMAP's AUTO mode), except that with ``cameras="auto"`` photos of one size
   without any EXIF focal length (or with ``camera_params``) share one camera
   (:func:`shares_one_camera`); ``single``: all photos one camera, ``per-photo``: one each.
2. :func:`.pairs.plan_pairs` decides which pairs to match (exhaustive, vocabulary-tree
   retrieval, sequential, spatial; auto by the number of photos), then :func:`match_features`
   matches exactly those and verifies them geometrically (pairs already matched in the
   database are skipped too). With ``--executor ray`` extraction and matching
   run on the cluster and give the same database (:mod:`mvsrecon.sfm.cluster`).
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

import collections
import contextlib
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from ..errors import InputError, SfMError
from ..utils.lazy import import_pycolmap
from ..utils.ray_cluster import joined
from .config import PP_MIN_PHOTOS, SfMConfig
from .intake import ImageSet, name_list
from .pairs import plan_pairs, require_gps, resolve_matcher, write_pairs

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


PAIRS_FILE = ".pairs.txt"
"""The match list :func:`match_features` hands to COLMAP (the planned pairs)."""
IMPORT_TMP = ".database.import.db"
"""Where :func:`import_images` builds a new database before renaming it to ``database.db``."""


def reader_options(conf: SfMConfig) -> Any:
    pycolmap = import_pycolmap()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = conf.camera_model
    if conf.camera_params:
        reader.camera_params = conf.camera_params
    return reader


def camera_mode(conf: SfMConfig, database: str | Path | None = None) -> Any:
    """COLMAP's camera mode for ``conf.cameras``; given the imported ``database``, SINGLE when its
    photos share one camera (``--cameras auto`` decided so at import, :func:`shares_one_camera`)."""
    pycolmap = import_pycolmap()
    if conf.cameras == "single" or (database is not None and _num_cameras(database) == 1):
        return pycolmap.CameraMode.SINGLE
    return pycolmap.CameraMode.PER_IMAGE if conf.cameras == "per-photo" else pycolmap.CameraMode.AUTO


def _num_cameras(database: str | Path) -> int:
    import sqlite3  # noqa: PLC0415

    con = sqlite3.connect(database)
    try:
        return int(con.execute("SELECT COUNT(*) FROM cameras").fetchone()[0])
    finally:
        con.close()


def shares_one_camera(database: str | Path, images: ImageSet, conf: SfMConfig) -> bool:
    """``--cameras auto``'s evidence for one shared camera, read from a database that COLMAP's AUTO
    mode imported: more than one photo, all of one size, more than one camera (else nothing to
    share), and either ``--camera-params`` (one calibration given for all) or no camera with an
    EXIF focal length (renders, video frames, stripped metadata), so nothing tells the photos apart. A focal length per such photo lets a
    long walk bend (the 400-view street: largest pairwise rotation error 2.0 deg, 0.33 deg with one
    camera; bench/README "SfM at scale")."""
    if len(images.names) < 2 or len(set(images.sizes.values())) != 1:
        return False
    db = import_pycolmap().Database.open(str(database))
    try:
        cameras = db.read_all_cameras()
    finally:
        db.close()
    return len(cameras) > 1 and (bool(conf.camera_params) or not any(c.has_prior_focal_length for c in cameras))


def imported_names(database: str | Path) -> list[str]:
    """The image names of a COLMAP database in image-id order, or [] when it has no images
    table or its ids are not 1, 2, ... (not a database :func:`import_images` made)."""
    import sqlite3  # noqa: PLC0415

    if not Path(database).is_file():
        return []
    con = sqlite3.connect(database)
    try:
        rows = con.execute("SELECT image_id, name FROM images ORDER BY image_id").fetchall()
    except sqlite3.Error:
        return []
    finally:
        con.close()
    return [name for _, name in rows] if [i for i, _ in rows] == list(range(1, len(rows) + 1)) else []


def import_images(database: str | Path, images: ImageSet, conf: SfMConfig) -> None:
    """Write every photo of ``images`` (camera, rig, frame, image rows) into ``database``, in
    name order, before any feature is extracted.

    COLMAP's extractor gives a new photo the next image id when its thread finishes, so ids
    (and the model built on them) would depend on thread timing; imported first, photo ``k``
    of the sorted names is image ``k`` on every run, and the extractor only adds features.
    The database is built as ``IMPORT_TMP`` and renamed, so a kill leaves either all photos
    or no database; one whose photos are not exactly ``images.names`` in that order (other
    photos, or made otherwise) is rebuilt.
    """
    pycolmap = import_pycolmap()
    database = Path(database)
    if imported_names(database) == list(images.names):
        return
    if conf.cameras == "single" and len(set(images.sizes.values())) > 1:
        by_size: dict[tuple[int, int], list[str]] = {}
        for name, size in images.sizes.items():
            by_size.setdefault(size, []).append(name)
        listing = "; ".join(f"{w}x{h}: {len(n)} (e.g. {n[0]})" for (w, h), n in by_size.items())
        raise InputError(f"--cameras single needs photos of one size, found {listing}", images.source,
                         "use --cameras auto, or remove the photos of the other sizes")
    tmp = database.with_name(IMPORT_TMP)
    for path in (tmp, tmp.with_name(tmp.name + "-journal"), database, database.with_name(database.name + "-journal")):
        path.unlink(missing_ok=True)
    pycolmap.Database.open(str(tmp)).close()
    pycolmap.import_images(tmp, images.folder, camera_mode=camera_mode(conf), image_names=list(images.names),
                           options=reader_options(conf))
    if conf.cameras == "auto" and shares_one_camera(tmp, images, conf):
        tmp.unlink()
        pycolmap.Database.open(str(tmp)).close()
        pycolmap.import_images(tmp, images.folder, camera_mode=pycolmap.CameraMode.SINGLE,
                               image_names=list(images.names), options=reader_options(conf))
    missing = sorted(set(images.names) - set(imported_names(tmp)))
    if missing:
        raise SfMError(f"COLMAP could not read {len(missing)} photo(s): {name_list(missing)}",
                       database.parent / "logs", "the COLMAP log in this folder says why; remove those photos or convert them to JPEG or PNG")
    tmp.rename(database)


def extraction_options(conf: SfMConfig, threads: int | None = None) -> Any:
    """COLMAP's extraction options of ``conf`` (on ``threads``, default ``conf``'s)."""
    extraction = import_pycolmap().FeatureExtractionOptions()
    extraction.num_threads = conf.pycolmap_threads if threads is None else threads
    extraction.max_image_size = conf.max_image_size
    extraction.sift.max_num_features = conf.max_num_features
    return extraction


def extract_features(database: str | Path, images: ImageSet, conf: SfMConfig) -> dict:
    """SIFT features of every image of ``images`` into ``database`` (:func:`import_images` first),
    here or, with ``--executor ray``, on the Ray cluster (:mod:`mvsrecon.sfm.cluster`).

    Resumes a partial database: images whose features are there are skipped (COLMAP's own
    check; it writes each image's keypoints and descriptors in one transaction). Returns
    {"extracted": photos extracted by this call} (and "workers" on Ray).
    """
    from .cluster import extract_on_cluster, without_features

    pycolmap = import_pycolmap()
    import_images(database, images, conf)
    if conf.executor == "ray":
        return extract_on_cluster(database, images, conf)
    todo = without_features(database, images.names)
    pycolmap.extract_features(Path(database), images.folder, image_names=list(images.names),
                              camera_mode=camera_mode(conf, database), reader_options=reader_options(conf),
                              extraction_options=extraction_options(conf), device=pycolmap.Device.cpu)
    return {"extracted": len(todo)}


def matching_options(conf: SfMConfig, threads: int | None = None) -> tuple[Any, Any]:
    """COLMAP's matching and verification options of ``conf`` (on ``threads``, default ``conf``'s)."""
    pycolmap = import_pycolmap()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = conf.pycolmap_threads if threads is None else threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = conf.seed  # reseeded at every estimation: per pair, not per thread
    return matching, verification


def match_features(database: str | Path, conf: SfMConfig, pairs: list[tuple[str, str]] | None = None) -> dict:
    """Match the image-name ``pairs`` (default: :func:`.pairs.plan_pairs` for ``conf.matcher``) and
    verify them geometrically, here or, with ``--executor ray``, on the Ray cluster
    (:mod:`mvsrecon.sfm.cluster`). Locally the pairs go to COLMAP as a match list (``.pairs.txt``
    beside the database). Pairs already matched in the database are skipped (resume). Returns
    {"matched_pairs": pairs matched by this call} (and "workers" on Ray)."""
    from .cluster import match_on_cluster, unmatched

    pycolmap = import_pycolmap()
    database = Path(database)
    if pairs is None:
        pairs = plan_pairs(database, conf, database.parent)
    if conf.executor == "ray":
        return match_on_cluster(database, conf, pairs)
    todo = unmatched(database, pairs)
    matching, verification = matching_options(conf)
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(write_pairs(pairs, database.parent / PAIRS_FILE))
    pycolmap.match_image_pairs(database, matching_options=matching, pairing_options=pairing,
                               verification_options=verification, device=pycolmap.Device.cpu)
    return {"matched_pairs": len(todo)}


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
    refined_principal_points: int = 0
    """Cameras whose principal point the final bundle adjustment refined (:func:`refine_principal_points`)."""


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
        opts.num_threads, opts.random_seed, opts.min_model_size = conf.mapping_threads, conf.seed, 2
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
    refined = 0
    if conf.refine_principal_point and not conf.camera_params:
        best, refined = refine_principal_points(best, conf)
    return MappingResult(best, num_models, attempts, refined)


PP_MAX_SHIFT = 0.1
"""A refined principal point further than this fraction of the image's longer side from where it
started is not believed (a degenerate capture: forward motion, one plane) and is put back."""


def refine_principal_points(rec: Any, conf: SfMConfig) -> tuple[Any, int]:
    """A final bundle adjustment of a copy of ``rec`` that also refines the principal point of every
    camera at least :data:`~.config.PP_MIN_PHOTOS` registered photos share (the other cameras'
    intrinsics held). Returns (the refined copy, how many cameras it refined), or (``rec``, 0) when
    no camera qualifies, the solve fails or a point moves more than :data:`PP_MAX_SHIFT`.

    COLMAP holds the principal point at the image centre throughout mapping, since one photo cannot
    pin it; many photos of one camera can. On the Strecha sets the calibrated one is 15-17 px from
    the centre, which tilts every camera by about 0.4 deg: refined, fountain-P11's rotation error
    fell from 0.49 to 0.06 deg (bench/README "Poses on real photos").
    """
    pycolmap = import_pycolmap()
    by_camera = collections.Counter(rec.image(i).camera_id for i in rec.reg_image_ids())
    refine = sorted(c for c, n in by_camera.items() if n >= PP_MIN_PHOTOS)
    if not refine:
        return rec, 0
    out = pycolmap.Reconstruction(rec)
    config = pycolmap.BundleAdjustmentConfig()
    for i in sorted(out.reg_image_ids()):
        config.add_image(i)
    for c in sorted(set(by_camera) - set(refine)):
        config.set_constant_cam_intrinsics(c)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.THREE_POINTS)
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_principal_point = True
    options.print_summary = False
    options.ceres.solver_options.num_threads = max(conf.mapping_threads, 1)
    if not pycolmap.create_default_bundle_adjuster(options, config, out).solve().is_solution_usable():
        return rec, 0
    for c in refine:
        old, new = rec.cameras[c], out.cameras[c]
        shift = ((new.principal_point_x - old.principal_point_x) ** 2
                 + (new.principal_point_y - old.principal_point_y) ** 2) ** 0.5
        if shift > PP_MAX_SHIFT * max(old.width, old.height):  # not believed: a degenerate capture
            return rec, 0
    return out, len(refine)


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
        matcher = resolve_matcher(conf, len(images.names))
        if matcher == "spatial":  # fail before the long extraction when no photo has GPS
            import_images(database, images, conf)
            require_gps(database)
        # one connection to the cluster for both steps (each joins it only when not joined)
        with joined(conf.ray_address) if conf.executor == "ray" else contextlib.nullcontext():
            emit("extracting features", "begin")
            extracted = extract_features(database, images, conf)
            emit("extracting features", "end")
            features = read_database_report(database).num_features

            emit(f"planning pairs ({matcher})", "begin")
            pairs = plan_pairs(database, conf, out)
            emit(f"planning pairs ({matcher})", "end")

            emit("matching", "begin")
            matched = match_features(database, conf, pairs)
            emit("matching", "end")
        workers: dict[str, dict] = {}
        for done in (extracted, matched):
            for worker, counts in done.pop("workers", {}).items():
                workers.setdefault(worker, {}).update(counts)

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
    return {**stats, "matcher": matcher, "planned_pairs": len(pairs), "verified_pairs": len(report.verified_pairs),
            "cameras_with_exif_focal": report.cameras_with_prior,
            "mapping_attempts": mapping.attempts, "models": mapping.num_models,
            "refined_principal_points": mapping.refined_principal_points,
            "versions": {"pycolmap": pycolmap.__version__, "colmap": str(pycolmap.COLMAP_version),
                         "colmap_build": str(pycolmap.COLMAP_build)},
            "features": features, "num_cameras": report.num_cameras, **extracted, **matched, "workers": workers}


def undistort_job(sparse_dir: str | Path, image_dir: str | Path, out_dir: str | Path, *,
                  emit: Callable[..., None], num_threads: int = -1) -> str:
    """:func:`undistort` for ``run_isolated`` (Ctrl-C safe; ``emit`` unused); COLMAP's log in ``out_dir/logs``."""
    out_dir = Path(out_dir)
    with colmap_log(out_dir / "logs"):
        undistort(sparse_dir, image_dir, out_dir, num_threads=num_threads)
    return str(out_dir)
