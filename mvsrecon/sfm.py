"""Structure from motion with pycolmap: the only module that drives pycolmap's SfM.

The steps, each a function the SfM stage (:mod:`mvsrecon.pipeline.sfm_stage`) calls in turn:

1. :func:`collect_images` - the usable photos of a folder: other files skipped with a note,
   undecodable or truncated images named and skipped, byte-identical duplicates dropped, photos
   with an EXIF rotation written upright (COLMAP ignores EXIF orientation, our image reader
   applies it; upright copies make both see the same pixels).
2. :func:`extract_features` - SIFT into the COLMAP database. COLMAP skips images whose
   keypoints and descriptors are already in the database, so an interrupted extraction resumes
   where it stopped. An EXIF focal length becomes the camera's focal-length prior; photos
   whose EXIF names the same camera, focal length and size share one camera, others get one
   camera each (COLMAP's AUTO mode) unless ``single_camera``.
3. :func:`match_features` - exhaustive or sequential matching plus geometric verification
   (pairs already matched in the database are skipped too).
4. :func:`build_model` - incremental or global mapping; the model that registers the most
   images is kept. When some images fail to register, incremental mapping is retried once with
   relaxed registration thresholds and the better model is kept.
5. :func:`undistort` - a standard COLMAP dense workspace (``images/``, ``sparse/``, ``stereo/``)
   with PINHOLE cameras, which COLMAP's own MVS tools and ours both read.

pycolmap's calls are opaque and long, and their native threads ignore Ctrl-C: :func:`colmap_steps`
runs steps 2-5 in a child process (:func:`run_isolated`) that Ctrl-C kills outright, reporting
each step to the parent's progress display; :func:`colmap_log` sends COLMAP's log to a file.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pickle
import select
import shutil
import subprocess
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from . import errors
from .config import to_dict
from .errors import ImageReadError, InputError, SfMError

MATCHERS = ("exhaustive", "sequential")
MAPPERS = ("incremental", "global")
EXHAUSTIVE_WARN_IMAGES = 300
"""Above this many images exhaustive matching gets slow (n²/2 pairs): the stage warns."""
NOT_AN_IMAGE = "not an image file"
UNDISTORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
"""Camera models without lens distortion; every other model is undistorted before MVS."""


def _pycolmap():
    import pycolmap  # noqa: PLC0415 (keeps `import mvsrecon` and `mvsrecon --help` fast)

    return pycolmap


def camera_model_names() -> list[str]:
    """Names of the camera models the installed pycolmap knows (``SIMPLE_RADIAL``, ``OPENCV``...)."""
    return [n for n in _pycolmap().CameraModelId.__members__ if n != "INVALID"]


# ----------------------------------------------------------------------------- config


@dataclass
class SfMConfig:
    """Options of the SfM stage. All but ``num_threads`` are hashed into ``stage.json``."""

    camera_model: str = "SIMPLE_RADIAL"
    """COLMAP camera model fitted to each camera (SIMPLE_RADIAL, RADIAL, OPENCV, PINHOLE, ...)."""
    single_camera: bool = False
    """All photos come from one camera with fixed zoom: share one set of intrinsics."""
    camera_params: str = ""
    """Known intrinsics as COLMAP's comma-separated parameter list of ``camera_model``
    (e.g. "f,cx,cy,k" for SIMPLE_RADIAL); empty = estimate them (EXIF focal length as prior)."""
    max_image_size: int = 3200
    """SIFT runs on images downscaled to this longer side (COLMAP's default); -1 = full size."""
    max_num_features: int = 8192
    """Most SIFT features kept per image."""
    matcher: str = "exhaustive"
    """exhaustive (every pair; up to a few hundred photos) or sequential (video frames in name order)."""
    sequential_overlap: int = 10
    """Sequential matching: each frame is matched with this many following frames."""
    mapper: str = "incremental"
    """incremental (COLMAP's mapper) or global (GLOMAP-style global SfM)."""
    relaxed_retry: bool = True
    """When some images fail to register, retry incremental mapping once with relaxed
    registration thresholds (15 inliers, 10% inlier ratio) and keep the better model."""
    undistort_max_image_size: int = -1
    """Longer side of the undistorted images of the dense workspace; -1 = as large as the photos."""
    seed: int = 0
    """Random seed of RANSAC and mapping, for repeatable models."""
    num_threads: int = -1
    """CPU threads for every step; -1 = all cores. Not part of the config hash."""

    def validate(self) -> None:
        """Raise InputError for option values that cannot work."""
        models = camera_model_names()
        if self.camera_model not in models:
            raise InputError(f"unknown camera model {self.camera_model!r}",
                             fix=f"choose one of: {', '.join(models)}")
        if self.matcher not in MATCHERS:
            raise InputError(f"unknown matcher {self.matcher!r}", fix=f"choose one of: {', '.join(MATCHERS)}")
        if self.mapper not in MAPPERS:
            raise InputError(f"unknown mapper {self.mapper!r}", fix=f"choose one of: {', '.join(MAPPERS)}")
        if self.mapper == "global" and not hasattr(_pycolmap(), "global_mapping"):
            raise InputError("the installed pycolmap has no global mapper",
                             fix="use --mapper incremental, or install pycolmap >= 3.12")
        if self.camera_params:
            n_expected = len(_pycolmap().Camera.create_from_model_name(
                0, self.camera_model, 1.0, 100, 100).params)
            try:
                values = [float(v) for v in self.camera_params.split(",")]
            except ValueError:
                values = []
            if len(values) != n_expected:
                info = _pycolmap().Camera.create_from_model_name(0, self.camera_model, 1.0, 100, 100).params_info
                raise InputError(f"--camera-params needs {n_expected} comma-separated numbers for "
                                 f"{self.camera_model} ({info}), got {self.camera_params!r}")
        for name in ("max_num_features", "sequential_overlap"):
            if getattr(self, name) < 1:
                raise InputError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("max_image_size", "undistort_max_image_size"):
            value = getattr(self, name)
            if value != -1 and value < 64:
                raise InputError(f"{name} must be -1 (full size) or at least 64, got {value}")


RUNTIME_FIELDS = ("num_threads",)
"""SfMConfig fields that change how fast the stage runs, not what it produces."""


def hashed_config(conf: SfMConfig) -> dict:
    """The part of ``conf`` that identifies the stage's outputs (``num_threads`` removed)."""
    data = to_dict(conf)
    for name in RUNTIME_FIELDS:
        data.pop(name, None)
    return data


# ----------------------------------------------------------------------------- images


@dataclass
class ImageSet:
    """The photos SfM runs on, and what was left out and why."""

    source: Path
    """The folder the user gave."""
    folder: Path
    """The folder COLMAP reads: ``source``, or a folder of upright copies (see ``rotated``)."""
    names: list[str]
    """Usable image file names inside ``folder``, sorted."""
    skipped: list[tuple[str, str]] = field(default_factory=list)
    """(file name, reason) of the files left out: not an image, unreadable, truncated."""
    duplicates: list[tuple[str, str]] = field(default_factory=list)
    """(file name, name of the identical image kept) of byte-identical copies left out."""
    rotated: list[str] = field(default_factory=list)
    """Images whose EXIF orientation was applied by writing an upright copy."""
    sizes: dict[str, tuple[int, int]] = field(default_factory=dict)
    """(width, height) of every usable image (after EXIF orientation)."""


def images_fingerprint(folder: str | Path) -> str:
    """A cheap identity of an image folder: sha256 of its image names and byte sizes.

    Changes when photos are added, removed, renamed or replaced by files of another size.
    """
    from .io.images import list_images  # noqa: PLC0415

    images, _ = list_images(folder)
    h = hashlib.sha256()
    for p in images:
        h.update(f"{p.name}\0{p.stat().st_size}\n".encode())
    return h.hexdigest()[:16]


def check_image(path: Path) -> tuple[int, int]:
    """(width, height) of a decodable image; ImageReadError if it is corrupt or truncated.

    The whole file is decoded (JPEGs at 1/8 scale: libjpeg's DCT scaling is fast and still
    reads every byte), because COLMAP reads a truncated JPEG silently, grey where data ends.
    """
    from PIL import Image  # noqa: PLC0415

    from .io.images import image_size  # noqa: PLC0415

    size = image_size(path)  # ImageReadError for a bad header
    try:
        with Image.open(path) as img:
            if img.format == "JPEG":
                img.draft("RGB", (max(1, img.width // 8), max(1, img.height // 8)))
            img.load()
    except (OSError, ValueError, SyntaxError) as e:
        raise ImageReadError(f"cannot decode image ({e})", path,
                             "the file is corrupt or truncated: replace it or remove it") from e
    return size


def _file_digest(path: Path) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _write_upright(src: Path, dst: Path) -> None:
    """Write ``src`` with its EXIF orientation applied and the orientation tag removed."""
    from PIL import Image, ImageOps  # noqa: PLC0415

    from .io.atomic import atomic_path  # noqa: PLC0415

    with Image.open(src) as img:
        exif = img.getexif()
        upright = ImageOps.exif_transpose(img)
        exif.pop(0x0112, None)
        with atomic_path(dst) as tmp:
            if img.format == "JPEG":
                upright.save(tmp, format="JPEG", quality=95, exif=exif.tobytes())
            else:
                upright.save(tmp, format=img.format or "PNG")


def collect_images(folder: str | Path, work_dir: str | Path, *,
                   on_image: Callable[[str], None] | None = None) -> ImageSet:
    """The usable photos of ``folder`` (see :class:`ImageSet`).

    ``work_dir`` receives ``images_upright/`` when some photo has an EXIF rotation.
    ``on_image(name)`` is called after each file is checked (for a progress bar).
    Raises InputError when the folder is missing or holds fewer than two usable images.
    """
    from .io.images import exif_orientation, list_images  # noqa: PLC0415

    folder = Path(folder)
    images, others = list_images(folder)
    skipped = [(p.name, NOT_AN_IMAGE) for p in others]
    names: list[str] = []
    duplicates: list[tuple[str, str]] = []
    sizes: dict[str, tuple[int, int]] = {}
    rotated: list[str] = []
    seen: dict[str, str] = {}
    for p in images:
        try:
            size = check_image(p)
            orientation = exif_orientation(p)
        except (ImageReadError, InputError) as e:
            skipped.append((p.name, e.message))
        else:
            digest = _file_digest(p)
            if digest in seen:
                duplicates.append((p.name, seen[digest]))
            else:
                seen[digest] = p.name
                names.append(p.name)
                sizes[p.name] = size
                if orientation != 1:
                    rotated.append(p.name)
        if on_image is not None:
            on_image(p.name)

    if len(names) < 2:
        detail = "; ".join(f"{n}: {r}" for n, r in skipped + [(d, f"duplicate of {o}") for d, o in duplicates])
        found = "no usable image" if not names else f"only one usable image ({names[0]})"
        raise InputError(f"structure from motion needs at least 2 overlapping photos, found {found}"
                         + (f" (left out: {detail})" if detail else ""), folder,
                         "add more photos of the scene, taken from different positions")

    read_folder = folder
    if rotated:
        read_folder = Path(work_dir) / "images_upright"
        read_folder.mkdir(parents=True, exist_ok=True)
        for name in names:
            dst = read_folder / name
            if name in rotated:
                if not dst.exists():
                    _write_upright(folder / name, dst)
            elif not dst.exists():
                try:
                    os.symlink((folder / name).resolve(), dst)
                except OSError:
                    shutil.copy2(folder / name, dst)
    return ImageSet(source=folder, folder=read_folder, names=names, skipped=skipped,
                    duplicates=duplicates, rotated=rotated, sizes=sizes)


# ----------------------------------------------------------------------------- plumbing


def run_isolated(target: Callable[..., Any], *args: Any, on_event: Callable[..., None] | None = None,
                 stderr_file: str | Path | None = None, **kwargs: Any) -> Any:
    """Run ``target(*args, emit=..., **kwargs)`` in a fresh Python process; return its result.

    pycolmap's long calls run native threads that neither Python signals nor its cancellation
    token stop (a cancelled call returns while its threads go on writing the database, and a
    second call on the same database then aborts the process). In a child process, Ctrl-C
    kills them all at once: the parent kills the child and re-raises KeyboardInterrupt, and the
    database is left as a kill leaves it (SQLite keeps it consistent; :func:`repair_database`
    tidies it on resume). A native crash of pycolmap becomes an SfMError instead of taking
    the caller down.

    ``target`` is a module-level function taking ``emit``; each ``emit(*event)`` in the child
    calls ``on_event(*event)`` here. Arguments are pickled; events and the result must be
    JSON values. MvsreconErrors raised in the child are re-raised here with their message,
    path and fix. The child's stdout and stderr (native logs, crash dumps) go to ``stderr_file``.
    The child is started as ``python -m mvsrecon.sfm``, so scripts need no ``__main__`` guard.
    """
    if stderr_file is not None:
        Path(stderr_file).parent.mkdir(parents=True, exist_ok=True)
    read_fd, write_fd = os.pipe()
    log = open(stderr_file, "ab") if stderr_file is not None else subprocess.DEVNULL  # noqa: SIM115
    try:
        child = subprocess.Popen([sys.executable, "-m", "mvsrecon.sfm", "--child", str(write_fd)],
                                 stdin=subprocess.PIPE, stdout=log, stderr=log, pass_fds=(write_fd,))
    finally:
        os.close(write_fd)
        if log is not subprocess.DEVNULL:
            log.close()
    buffer = b""
    try:
        child.stdin.write(pickle.dumps((target.__module__, target.__name__, args, kwargs)))
        child.stdin.close()
        while True:
            ready, _, _ = select.select([read_fd], [], [], 0.2)
            if not ready:
                continue
            chunk = os.read(read_fd, 1 << 16)
            if not chunk:  # the child closed its end without a result: it died
                child.wait()
                raise SfMError(f"pycolmap stopped unexpectedly (exit code {child.returncode})", stderr_file,
                               "rerun the same command to resume; if it fails again, this file and the "
                               "COLMAP log beside it say where it stopped")
            buffer += chunk
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                kind, *payload = json.loads(line)
                if kind == "event":
                    if on_event is not None:
                        on_event(*payload)
                elif kind == "result":
                    return payload[0]
                elif kind == "error":
                    name, message, path, fix = payload
                    raise getattr(errors, name, SfMError)(message, path, fix)
                else:  # "crash": an unexpected Python exception in the child
                    raise RuntimeError(f"in the pycolmap child process: {payload[0]}")
    finally:
        os.close(read_fd)
        if child.poll() is None:
            child.kill()
        child.wait()


def _child_main(fd: int) -> None:
    """Body of a :func:`run_isolated` child: read the job from stdin, report on pipe ``fd``."""
    import importlib  # noqa: PLC0415
    import signal  # noqa: PLC0415

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C reaches us too: the parent decides
    parent = os.getppid()

    def watch_parent() -> None:  # never outlive a parent that was killed (-9) or crashed
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(3)

    threading.Thread(target=watch_parent, daemon=True).start()
    channel = os.fdopen(fd, "w", buffering=1)

    def send(*message: Any) -> None:
        channel.write(json.dumps(list(message)) + "\n")
        channel.flush()

    module, name, args, kwargs = pickle.load(sys.stdin.buffer)
    try:
        target = getattr(importlib.import_module(module), name)
        send("result", target(*args, emit=lambda *event: send("event", *event), **kwargs))
    except errors.MvsreconError as e:
        send("error", type(e).__name__, e.message, None if e.path is None else str(e.path), e.fix)
    except BaseException as e:  # noqa: BLE001 - reported to the parent
        send("crash", f"{type(e).__name__}: {e}\n{traceback.format_exc()}")


@contextlib.contextmanager
def colmap_log(log_dir: str | Path) -> Iterator[Path]:
    """Send COLMAP's log to ``log_dir/colmap.log.<time>`` instead of the terminal.

    glog keeps writing to that file after the block (it cannot be pointed back to no file);
    only the terminal settings are restored.
    """
    pycolmap = _pycolmap()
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


def _threads(conf: SfMConfig) -> int:
    return conf.num_threads if conf.num_threads > 0 else -1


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
    pycolmap = _pycolmap()
    repair_database(database)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = conf.camera_model
    if conf.camera_params:
        reader.camera_params = conf.camera_params
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = _threads(conf)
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
    pycolmap = _pycolmap()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = _threads(conf)
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = conf.seed
    if conf.matcher == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = conf.sequential_overlap
        pairing.num_threads = _threads(conf)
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
    pycolmap = _pycolmap()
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


def _relax(options: Any) -> None:
    options.mapper.abs_pose_min_num_inliers = 15
    options.mapper.abs_pose_min_inlier_ratio = 0.1


def _largest(models: dict) -> Any:
    if not models:
        return None
    return max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))


def build_model(database: str | Path, image_dir: str | Path, work_dir: str | Path, conf: SfMConfig,
                *, num_images: int) -> MappingResult:
    """Map the matched database into models under ``work_dir``; keep the one with the most images.

    Raises SfMError (saying which images matched) when no model of at least two images results.
    """
    pycolmap = _pycolmap()
    work_dir = Path(work_dir)
    attempts: list[dict] = []
    best, num_models = None, 0

    def consider(models: dict, label: str) -> None:
        nonlocal best, num_models
        rec = _largest(models)
        attempts.append({"mapper": label, "models": len(models),
                         "registered": 0 if rec is None else int(rec.num_reg_images())})
        if rec is not None and (best is None or (rec.num_reg_images(), rec.num_points3D())
                                > (best.num_reg_images(), best.num_points3D())):
            best, num_models = rec, len(models)

    if conf.mapper == "global":
        options = pycolmap.GlobalPipelineOptions()
        options.num_threads = _threads(conf)
        options.random_seed = conf.seed
        options.min_model_size = 2
        out = work_dir / "global"
        out.mkdir(parents=True, exist_ok=True)
        consider(pycolmap.global_mapping(Path(database), Path(image_dir), out, options=options), "global")
    else:
        for relaxed in (False, True):
            if relaxed and (not conf.relaxed_retry or best is None or best.num_reg_images() >= num_images):
                break
            options = pycolmap.IncrementalPipelineOptions()
            options.num_threads = _threads(conf)
            options.random_seed = conf.seed
            options.min_model_size = 2
            if relaxed:
                _relax(options)
            out = work_dir / ("incremental_relaxed" if relaxed else "incremental")
            out.mkdir(parents=True, exist_ok=True)
            consider(pycolmap.incremental_mapping(Path(database), Path(image_dir), out, options=options),
                     "incremental (relaxed)" if relaxed else "incremental")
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
        lines.append(f"photos that match no other photo: {_name_list(lonely)}")
    lines.append("registered images: none")
    return SfMError("\n  ".join(lines), where,
                    "the photos must overlap: take them from nearby positions around the object "
                    "(about 60-80% overlap between neighbours), with texture and sharp focus")


def _name_list(names: list[str], limit: int = 12) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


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
    pycolmap = _pycolmap()
    options = pycolmap.UndistortCameraOptions()
    options.max_image_size = max_image_size
    pycolmap.undistort_images(Path(out_dir), Path(sparse_dir), Path(image_dir), output_type="COLMAP",
                              undistort_options=options, num_threads=num_threads)
    return Path(out_dir)


def needs_undistortion(rec: Any) -> list[str]:
    """Names of the camera models in ``rec`` that carry lens distortion (empty when pinhole only)."""
    return sorted({c.model_name for c in rec.cameras.values() if c.model_name not in UNDISTORTED_MODELS})



# ----------------------------------------------------------------------------- the child-process jobs


STEP_NAMES = ("extracting features", "matching", "mapping", "undistorting")


def colmap_steps(out: str | Path, images: ImageSet, conf: SfMConfig, *, emit: Callable[..., None]) -> dict:
    """Steps 2-5 (module docstring) for the SfM stage, meant to run under :func:`run_isolated`.

    Writes ``out/database.db``, the kept model to ``out/.sparse.tmp`` and the dense workspace
    to ``out/.dense.tmp`` (the stage renames them when it accepts them), COLMAP's log to
    ``out/logs``. Emits ``("start", step)`` and ``("done", step)`` for each step of
    :data:`STEP_NAMES`. Returns the facts the stage summary needs.
    """
    out = Path(out)
    database = out / "database.db"
    with colmap_log(out / "logs"):
        emit("start", "extracting features")
        extract_features(database, images, conf)
        emit("done", "extracting features")
        features = read_database_report(database).num_features

        emit("start", "matching")
        match_features(database, conf)
        emit("done", "matching")

        emit("start", "mapping")
        mapping = build_model(database, images.folder, out / ".mapping", conf, num_images=len(images.names))
        write_model(mapping.reconstruction, out / ".sparse.tmp")
        stats = model_stats(mapping.reconstruction, images.names)
        shutil.rmtree(out / ".mapping", ignore_errors=True)
        emit("done", "mapping")

        emit("start", "undistorting")
        undistort(out / ".sparse.tmp", images.folder, out / ".dense.tmp",
                  max_image_size=conf.undistort_max_image_size, num_threads=_threads(conf))
        emit("done", "undistorting")
        report = read_database_report(database)
    pycolmap = _pycolmap()
    return {"features": features, "stats": stats, "num_models": mapping.num_models,
            "versions": {"pycolmap": pycolmap.__version__, "colmap": str(pycolmap.COLMAP_version),
                         "colmap_build": str(pycolmap.COLMAP_build)},
            "attempts": mapping.attempts, "verified_pairs": len(report.verified_pairs),
            "cameras_with_prior": report.cameras_with_prior, "num_cameras": report.num_cameras}


def undistort_job(sparse_dir: str | Path, image_dir: str | Path, out_dir: str | Path, *,
                  emit: Callable[..., None], num_threads: int = -1) -> str:
    """:func:`undistort` for :func:`run_isolated` (Ctrl-C safe); COLMAP's log in ``out_dir/logs``."""
    out_dir = Path(out_dir)
    with colmap_log(out_dir / "logs"):
        emit("start", "undistorting")
        undistort(sparse_dir, image_dir, out_dir, num_threads=num_threads)
        emit("done", "undistorting")
    return str(out_dir)


if __name__ == "__main__" and len(sys.argv) == 3 and sys.argv[1] == "--child":
    from mvsrecon.sfm import _child_main as _main  # the importable copy, not this __main__ one

    _main(int(sys.argv[2]))
