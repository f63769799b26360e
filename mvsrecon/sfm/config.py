"""The options of the SfM stage."""
from __future__ import annotations

from dataclasses import dataclass

from ..config import to_dict
from ..errors import InputError
from ..stage import option_name
from ..utils.lazy import import_pycolmap
from ..utils.limits import INT32_MAX, SEED_MAX, check_int, check_threads
from ..utils.ray_cluster import EXECUTORS, check_executor  # noqa: F401 - EXECUTORS: the --executor choices (help)

MATCHERS = ("exhaustive", "sequential")
MAPPERS = ("incremental", "global")
MAX_FEATURES = 1_000_000
"""Most SIFT features per image, and most frames a sequential match reaches, an option may ask for."""


@dataclass
class SfMConfig:
    """Options of the SfM stage. All but ``threads``, ``deterministic``, ``executor`` and
    ``ray_address`` (how it runs, not what it makes) are hashed into ``stage.json``."""

    camera_model: str = "SIMPLE_RADIAL"
    """COLMAP camera model fitted to each camera (SIMPLE_RADIAL, RADIAL, OPENCV, PINHOLE, ...)."""
    single_camera: bool = False
    """All photos come from one camera with fixed zoom: share one set of intrinsics."""
    camera_params: str = ""
    """Known intrinsics as COLMAP's comma-separated parameter list of --camera-model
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
    """The part of ``conf`` that identifies the stage's outputs: all but :data:`RUN_OPTIONS`."""
    return {k: v for k, v in to_dict(conf).items() if k not in RUN_OPTIONS}
