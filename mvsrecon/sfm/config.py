"""The options of the SfM stage."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..config import to_dict
from ..errors import InputError
from ..stage import option_name
from ..utils.files import sha256_file
from ..utils.lazy import import_pycolmap
from ..utils.limits import INT32_MAX, SEED_MAX, check_int, check_threads
from ..utils.ray_cluster import EXECUTORS, check_executor  # noqa: F401 - EXECUTORS: the --executor choices (help)

CAMERAS = ("auto", "single", "per-photo")
PP_MIN_PHOTOS = 8
"""A camera's principal point is refined in the final bundle adjustment when at least this many
registered photos share it (fewer, or one per photo, cannot pin it down: it stays at the centre)."""
MATCHERS = ("auto", "exhaustive", "vocabtree", "sequential", "spatial")
AUTO_EXHAUSTIVE_MAX_IMAGES = 64
"""``--matcher auto`` matches every pair up to this many photos and by retrieval (vocabtree) above:
where the seconds of planning + matching cross on rendered 640x480 streets (bench/sfm_scale.py:
50 photos 35 s exhaustive vs 48 s vocabtree incl. its 21 s vocabulary, 100 photos 129 s vs 78 s;
the same poses within 0.01 deg)."""
MAX_NUM_NEIGHBORS = 1000
MAPPERS = ("incremental", "global")
MAX_FEATURES = 1_000_000
"""Most SIFT features per image, and most frames a sequential match reaches, an option may ask for."""


@dataclass
class SfMConfig:
    """Options of the SfM stage. All but ``threads``, ``deterministic``, ``executor`` and
    ``ray_address`` (how it runs, not what it makes) are hashed into ``stage.json``."""

    camera_model: str = "SIMPLE_RADIAL"
    """COLMAP camera model fitted to each camera (SIMPLE_RADIAL, RADIAL, OPENCV, PINHOLE, ...)."""
    cameras: str = field(default="auto", metadata={"choices": CAMERAS})
    """Which photos share one set of intrinsics. auto: photos of one size without an EXIF focal
    length (renders, video frames, stripped metadata) or with --camera-params share one camera, said
    in the summary; others one per EXIF camera, focal length and size (COLMAP's rule). single: all
    photos (one camera, fixed zoom). per-photo: every photo its own (different cameras or zoom
    settings, no EXIF)."""
    refine_principal_point: bool = True
    """Refine the principal point of each camera that at least 8 registered photos share, in a final
    bundle adjustment (focal length and distortion are refined throughout); off, or with
    --camera-params: it stays where it is (the image centre, or the given value)."""
    camera_params: str = ""
    """Known intrinsics as COLMAP's comma-separated parameter list of --camera-model
    (e.g. "f,cx,cy,k" for SIMPLE_RADIAL); empty = estimate them (EXIF focal length as prior)."""
    max_image_size: int = 3200
    """SIFT runs on images downscaled to this longer side (COLMAP's default); -1 = full size."""
    max_num_features: int = 8192
    """Most SIFT features kept per image."""
    matcher: str = "auto"
    """auto (exhaustive up to 64 photos, vocabtree above: the measured crossover), exhaustive (every
    pair, n(n-1)/2), vocabtree (each photo with its --num-neighbors most similar by retrieval: pairs
    grow linearly), sequential (video frames in name order), spatial (nearest by EXIF GPS)."""
    num_neighbors: int = 20
    """vocabtree / spatial: each photo is matched with this many nearest photos (retrieval or GPS);
    sequential with --vocab-tree: loop-closure candidates per frame."""
    vocab_tree: str = ""
    """A COLMAP vocabulary tree file for vocabtree (and loop closure of sequential); empty = build
    one from the photos' own SIFT descriptors, cached in the output folder."""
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
    threads: int | None = None
    """CPU threads, at most the CPUs this machine has (default: all of them)."""
    deterministic: bool = True
    """Map on one thread, so the same photos and options give the same model, byte for byte, run
    after run (feature extraction, matching and undistortion use every thread either way); off:
    mapping uses every thread, faster on large scenes, but the model and cloud change slightly
    from run to run."""
    executor: str = "local"
    """local or ray: where the work runs (ray: on the workers of a Ray cluster; SfM sends them its
    feature extraction and matching, one CPU per photo or pair batch, the depth stage its views, each
    on --threads CPUs (default 1) or one GPU with --device cuda)."""
    ray_address: str | None = None
    """HEAD:PORT of the Ray cluster for --executor ray (default: join the local one or start one, as
    ray.init() does)."""

    def validate(self) -> None:
        """Raise InputError, naming the flag, for option values that cannot work."""
        models = [n for n in import_pycolmap().CameraModelId.__members__ if n != "INVALID"]
        if self.camera_model not in models:
            raise InputError(f"unknown --camera-model {self.camera_model!r}",
                             fix=f"choose one of: {', '.join(models)}")
        if self.cameras not in CAMERAS:
            raise InputError(f"unknown --cameras {self.cameras!r}", fix=f"choose one of: {', '.join(CAMERAS)}")
        if self.matcher not in MATCHERS:
            raise InputError(f"unknown --matcher {self.matcher!r}", fix=f"choose one of: {', '.join(MATCHERS)}")
        if self.mapper not in MAPPERS:
            raise InputError(f"unknown --mapper {self.mapper!r}", fix=f"choose one of: {', '.join(MAPPERS)}")
        if self.mapper == "global" and not hasattr(import_pycolmap(), "global_mapping"):
            raise InputError("--mapper global: the installed pycolmap has no global mapper",
                             fix="use --mapper incremental, or install pycolmap >= 3.12")
        if self.camera_params:
            camera = import_pycolmap().Camera.create_from_model_name(0, self.camera_model, 1.0, 100, 100)
            try:
                values = [float(v) for v in self.camera_params.split(",")]
            except ValueError:
                values = []
            if len(values) != len(camera.params):
                raise InputError(f"--camera-params needs {len(camera.params)} comma-separated numbers for "
                                 f"{self.camera_model} ({camera.params_info}), got {self.camera_params!r}")
        check_int("--num-neighbors", self.num_neighbors, 1, MAX_NUM_NEIGHBORS)
        if self.vocab_tree and not Path(self.vocab_tree).is_file():
            raise InputError("--vocab-tree: no such file", self.vocab_tree,
                             "give a COLMAP vocabulary tree file, or leave --vocab-tree out to build one "
                             "from the photos")
        for name, most in (("max_num_features", MAX_FEATURES), ("sequential_overlap", MAX_FEATURES)):
            check_int(option_name(name), getattr(self, name), 1, most)
        for name in ("max_image_size", "undistort_max_image_size"):
            value = getattr(self, name)
            if value != -1 and not 64 <= value <= INT32_MAX:
                raise InputError(f"{option_name(name)} must be -1 (full size) or at least 64, got {value}")
        check_int("--seed", self.seed, 0, SEED_MAX, fix="any whole number from 0; the default is 0")
        check_threads(self.threads)
        check_executor(self.executor, self.ray_address)

    @property
    def pycolmap_threads(self) -> int:
        """``threads`` as pycolmap takes it (-1 = all cores)."""
        return self.threads if self.threads and self.threads > 0 else -1

    @property
    def mapping_threads(self) -> int:
        """Threads of the mapper: 1 when ``deterministic``, since its parallel search for the
        initial pair and its multi-threaded bundle adjustment depend on thread timing."""
        return 1 if self.deterministic else self.pycolmap_threads


RUN_OPTIONS = ("threads", "deterministic", "executor", "ray_address")
"""How the stage runs, not what it makes: left out of its config hash (a run resumes on a cluster
what a local run began, and the other way round)."""


def hashed_config(conf: SfMConfig) -> dict:
    """The part of ``conf`` that identifies the stage's outputs: all but :data:`RUN_OPTIONS`, with a
    given ``vocab_tree`` named by its content (sha256) rather than its path."""
    out = {k: v for k, v in to_dict(conf).items() if k not in RUN_OPTIONS}
    if conf.vocab_tree:
        out["vocab_tree"] = "sha256:" + sha256_file(conf.vocab_tree)[:16]
    return out
