"""Training-set readers: DTU (MVSNet layout), BlendedMVS, and `mvsrecon synthetic` scenes.

Each reader lists its samples (a reference view, its ranked sources, a DTU lighting) and
reads one view at a time as ``ViewData``: the RGB image, its K (at the image's resolution,
top-left pixel centre at (0,0)) and world-to-camera T, and for references the GT depth with
its validity mask at the image's resolution. ``depth_range(sample)`` is the range the
network's hypotheses cover. Layouts::

    DTU (MVSNet training set; the official MVSFormer code reads the full-resolution variant)
      Cameras/pair.txt                                   ranked sources of views 0-48
      Cameras/{vid:08d}_cam.txt  or  Cameras/train/...   cameras
      Rectified/{scan}_train/rect_{vid+1:03d}_{light}_r5000.png    (also Rectified/{scan}/,
                                                          DTU_origin/Rectified/{scan}/)
      Depths/{scan}_train/depth_map_{vid:04d}.pfm         (also Depths/{scan}/, Depths_raw/{scan}/)
      Depths/{scan}_train/depth_visual_{vid:04d}.png      validity mask (> 10), optional

    BlendedMVS (low-res set; the raw set nests it as {scan}/{scan}/{scan}/)
      {scan}/blended_images/{vid:08d}.jpg
      {scan}/cams/{vid:08d}_cam.txt, {scan}/cams/pair.txt
      {scan}/rendered_depth_maps/{vid:08d}.pfm           0 = no depth

    synthetic: an `mvsrecon synthetic` workspace (images/, sparse/, gt/depth/, gt/scene.json)
    or a folder of them; sources and depth ranges from scene preparation (as at inference).

Depth ranges of DTU and BlendedMVS follow the official loaders: with the cam file's
(DEPTH_MIN, DEPTH_INTERVAL[, DEPTH_NUM]), the interval is ``DEPTH_INTERVAL`` (DTU) or
``DEPTH_NUM * DEPTH_INTERVAL / num_depths`` (when DEPTH_NUM is given), times
``interval_scale`` (1.06), and the far plane is ``near + (num_depths - 1) * interval``.

DTU cam files come at a resolution that can differ from the images' (the MVSNet
``Cameras/train`` ones are for 1/4 of the 640x512 images); K is scaled by the power of two
that brings ``2 cx`` nearest to the image width (plain scaling, the MVSNet convention).
Depth maps of another resolution than their image are resized to it (nearest).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..errors import FormatError, InputError, WorkspaceError
from ..io.images import image_size, read_image
from ..io.mvsnet import MvsnetCam, read_cam_file, read_pair_file
from ..io.pfm import read_pfm
from .crop import resize_nearest


@dataclass(frozen=True)
class SampleRef:
    """One training sample: the reference view, its ranked sources, the DTU lighting (else None)."""

    scene: str
    ref: int
    sources: tuple[int, ...]
    light: int | None = None


@dataclass
class ViewData:
    """One view as read from disk: image (H,W,3) uint8, K (3,3), T (4,4); depth/mask (H,W) for references."""

    image: np.ndarray
    K: np.ndarray
    T: np.ndarray
    depth: np.ndarray | None = None
    mask: np.ndarray | None = None


class TrainingSet:
    """Base of the readers: ``samples``, ``read_view(sample, view, with_depth)``, ``depth_range(sample)``."""

    kind = ""
    default_source_pool: int | None = None
    """Sources are drawn from the first N ranked ones unless the config says otherwise (None: all)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.samples: list[SampleRef] = []

    def __len__(self) -> int:
        return len(self.samples)

    def read_view(self, sample: SampleRef, view: int, with_depth: bool) -> ViewData:
        raise NotImplementedError

    def depth_range(self, sample: SampleRef) -> tuple[float, float]:
        raise NotImplementedError

    def describe(self) -> str:
        scenes = len({s.scene for s in self.samples})
        return f"{self.kind}: {len(self.samples)} samples from {scenes} scene(s) in {self.root}"


# ----------------------------------------------------------------------------- helpers

def read_scan_list(scans: Sequence[str] | str | None, root: Path) -> list[str] | None:
    """Scan names from a list, or from a text file (one per line; relative to ``root`` if not found as given)."""
    if scans is None:
        return None
    if isinstance(scans, str):
        path = Path(scans)
        if not path.is_file() and (root / scans).is_file():
            path = root / scans
        if not path.is_file():
            raise InputError("scan list file not found", path,
                             "give data.scans as a list of names or an existing text file (one scan per line)")
        return [line.strip() for line in path.read_text().splitlines() if line.strip()]
    return [str(s) for s in scans]


def official_depth_range(cam: MvsnetCam, num_depths: int, interval_scale: float) -> tuple[float, float]:
    """(near, far) of the official DTU/BlendedMVS loaders (module docstring)."""
    interval = cam.depth_interval
    if cam.depth_num is not None:
        interval = cam.depth_num * cam.depth_interval / num_depths
    interval *= interval_scale
    return float(cam.depth_min), float(cam.depth_min + (num_depths - 1) * interval)


def camera_scale(K: np.ndarray, width: int) -> float:
    """The power of two s that brings ``2 s cx`` nearest to ``width``; InputError if none is within 25%."""
    cx = float(K[0, 2])
    if cx <= 0:
        raise FormatError(f"camera principal point cx = {cx} is not positive")
    s = 2.0 ** round(math.log2(width / (2 * cx)))
    if abs(2 * cx * s - width) > 0.25 * width:
        raise FormatError(f"camera intrinsics (cx = {cx:.1f}) do not fit images {width} px wide at any "
                          "power-of-two scale", fix="use the cam files made for these images")
    return s


def pfm_size(path: Path) -> tuple[int, int]:
    """(width, height) from a PFM header (reads the first bytes only)."""
    with open(path, "rb") as f:
        words = f.read(64).split()
    try:
        return int(words[1]), int(words[2])
    except (IndexError, ValueError):
        raise FormatError("not a PFM file (bad header)", path) from None


def _read_depth(path: Path) -> np.ndarray:
    depth = read_pfm(path)
    if depth.ndim != 2:
        raise FormatError(f"depth map must have one channel, got shape {depth.shape}", path)
    return np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)


def _fit(depth: np.ndarray, mask: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    if depth.shape == shape:
        return depth, mask
    h, w = shape
    return resize_nearest(depth, (h, w)), resize_nearest(mask, (h, w))


@lru_cache(maxsize=4096)
def _cam(path: str) -> MvsnetCam:
    return read_cam_file(path)


def _layout_error(kind: str, root: Path, expected: str, found: str) -> WorkspaceError:
    return WorkspaceError(f"not a {kind} training folder: {found}", root,
                          f"expected this layout under the folder:\n{expected}")


# ----------------------------------------------------------------------------- DTU

_DTU_LAYOUT = """    Cameras/pair.txt
    Cameras/00000000_cam.txt ...           (or Cameras/train/)
    Rectified/<scan>_train/rect_001_0_r5000.png ...   (or Rectified/<scan>/, DTU_origin/Rectified/<scan>/)
    Depths/<scan>_train/depth_map_0000.pfm ...        (or Depths/<scan>/, Depths_raw/<scan>/)"""


class DTUTrainingSet(TrainingSet):
    """The DTU training set in the MVSNet layout (module docstring); samples = scans x views x lights."""

    kind = "dtu"

    def __init__(self, root: str | Path, scans: Sequence[str] | str | None = None,
                 lights: Sequence[int] | None = None, num_depths: int = 192, interval_scale: float = 1.06):
        super().__init__(root)
        self.num_depths, self.interval_scale = num_depths, interval_scale
        root = self.root
        if not root.is_dir():
            raise InputError("dataset folder not found", root, "check data.root / --data")
        pair = next((p for p in (root / "Cameras" / "pair.txt", root / "pair.txt",
                                 root / "Cameras" / "train" / "pair.txt") if p.is_file()), None)
        if pair is None:
            raise _layout_error("DTU", root, _DTU_LAYOUT, "no Cameras/pair.txt")
        cam_dirs = [d for d in (root / "Cameras", root / "Cameras" / "train") if any(d.glob("*_cam.txt"))]
        if not cam_dirs:
            raise _layout_error("DTU", root, _DTU_LAYOUT, "no Cameras/<view>_cam.txt files")
        self.pairs = read_pair_file(pair)
        names = read_scan_list(scans, root)
        if names is None:
            names = self._find_scans()
        if not names:
            raise _layout_error("DTU", root, _DTU_LAYOUT, "no scan image folders under Rectified/")
        self.image_dirs, self.depth_dirs = {}, {}
        for scan in names:
            img_dir = next((d for d in (root / "Rectified" / f"{scan}_train", root / "Rectified" / scan,
                                        root / "DTU_origin" / "Rectified" / scan) if d.is_dir()), None)
            if img_dir is None:
                raise _layout_error("DTU", root, _DTU_LAYOUT, f"no image folder for scan {scan!r} "
                                    f"(Rectified/{scan}_train)")
            self.image_dirs[scan] = img_dir
            self.depth_dirs[scan] = self._depth_dir(scan, img_dir)
        probe_scan = names[0]
        probe = self._image_path(probe_scan, self.pairs[0][0], 0)
        width, _ = image_size(probe)
        self.cam_dir, self.cam_scale = self._pick_cameras(cam_dirs, width)
        lights = list(range(7)) if lights is None else [int(i) for i in lights]
        for scan in names:
            for ref, srcs in self.pairs:
                for light in lights:
                    self.samples.append(SampleRef(scan, ref, tuple(s for s, _ in srcs), light))

    def _find_scans(self) -> list[str]:
        for base in (self.root / "Rectified", self.root / "DTU_origin" / "Rectified"):
            if base.is_dir():
                found = sorted(d.name.removesuffix("_train") for d in base.iterdir()
                               if d.is_dir() and any(d.glob("rect_*.png")))
                if found:
                    return found
        return []

    def _depth_dir(self, scan: str, img_dir: Path) -> Path:
        """The first depth folder of the scan whose maps have the images' aspect ratio (so that they align)."""
        cands = [d for d in (self.root / "Depths_raw" / scan, self.root / "Depths" / f"{scan}_train",
                             self.root / "Depths" / scan) if d.is_dir() and any(d.glob("depth_map_*.pfm"))]
        if not cands:
            raise _layout_error("DTU", self.root, _DTU_LAYOUT, f"no depth maps for scan {scan!r} "
                                f"(Depths/{scan}_train/depth_map_XXXX.pfm)")
        image = next(img_dir.glob("rect_*.png"), None)
        if image is None:
            raise _layout_error("DTU", self.root, _DTU_LAYOUT, f"no rect_*.png images in {img_dir}")
        w, h = image_size(image)
        sizes = []
        for d in cands:
            dw, dh = pfm_size(next(d.glob("depth_map_*.pfm")))
            sizes.append(f"{d.relative_to(self.root)} {dw}x{dh}")
            if abs(dw / dh - w / h) < 0.01 * w / h:
                return d
        raise FormatError(f"no depth maps of scan {scan!r} match its {w}x{h} images: {', '.join(sizes)}", img_dir,
                          "use Depths_raw/ with the full-resolution images and Depths/<scan>_train/ with the "
                          "640x512 Rectified/<scan>_train/ ones")

    def _pick_cameras(self, cam_dirs: list[Path], width: int) -> tuple[Path, float]:
        errors = []
        for d in cam_dirs:
            cam = read_cam_file(d / f"{self.pairs[0][0]:08d}_cam.txt")
            try:
                return d, camera_scale(cam.K, width)
            except FormatError as e:
                errors.append(f"{d.name}: {e.message}")
        raise FormatError("no camera folder matches the image size: " + "; ".join(errors), self.root,
                          "use the MVSNet cams (Cameras/ for full-resolution images, Cameras/train/ for 640x512)")

    def _image_path(self, scan: str, view: int, light: int) -> Path:
        return self.image_dirs[scan] / f"rect_{view + 1:03d}_{light}_r5000.png"

    def read_view(self, sample: SampleRef, view: int, with_depth: bool) -> ViewData:
        image = read_image(self._image_path(sample.scene, view, sample.light or 0))
        cam = _cam(str(self.cam_dir / f"{view:08d}_cam.txt"))
        K = cam.K.copy()
        K[:2] *= self.cam_scale
        out = ViewData(image, K, cam.T.copy())
        if with_depth:
            ddir = self.depth_dirs[sample.scene]
            depth = _read_depth(ddir / f"depth_map_{view:04d}.pfm")
            mask_path = ddir / f"depth_visual_{view:04d}.png"
            if mask_path.is_file():
                mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
                if mask is None:
                    raise FormatError("cannot read the depth mask image", mask_path)
                mask = resize_nearest(mask, depth.shape) > 10
                mask &= depth > 0
            else:
                mask = depth > 0
            out.depth, out.mask = _fit(depth, mask, image.shape[:2])
        return out

    def depth_range(self, sample: SampleRef) -> tuple[float, float]:
        cam = _cam(str(self.cam_dir / f"{sample.ref:08d}_cam.txt"))
        return official_depth_range(cam, self.num_depths, self.interval_scale)


# ----------------------------------------------------------------------------- BlendedMVS

_BLENDED_LAYOUT = """    <scan>/blended_images/00000000.jpg ...
    <scan>/cams/00000000_cam.txt ... and <scan>/cams/pair.txt
    <scan>/rendered_depth_maps/00000000.pfm ...
    (the raw high-resolution set: <scan>/<scan>/<scan>/ with the same folders)"""


class BlendedTrainingSet(TrainingSet):
    """BlendedMVS (low-res or raw layout); samples = every view with at least one source."""

    kind = "blended"
    default_source_pool = 7

    def __init__(self, root: str | Path, scans: Sequence[str] | str | None = None, num_depths: int = 192,
                 interval_scale: float = 1.06):
        super().__init__(root)
        self.num_depths, self.interval_scale = num_depths, interval_scale
        if not self.root.is_dir():
            raise InputError("dataset folder not found", self.root, "check data.root / --data")
        names = read_scan_list(scans, self.root)
        if names is None:
            names = sorted(d.name for d in self.root.iterdir() if d.is_dir() and self._base(d.name) is not None)
            if not names:
                raise _layout_error("BlendedMVS", self.root, _BLENDED_LAYOUT,
                                    "no <scan>/blended_images + cams/pair.txt folders")
        self.bases: dict[str, Path] = {}
        for scan in names:
            base = self._base(scan)
            if base is None:
                raise _layout_error("BlendedMVS", self.root, _BLENDED_LAYOUT,
                                    f"scan {scan!r} has no blended_images/ and cams/pair.txt")
            self.bases[scan] = base
            for ref, srcs in read_pair_file(base / "cams" / "pair.txt"):
                if srcs:
                    self.samples.append(SampleRef(scan, ref, tuple(s for s, _ in srcs)))

    def _base(self, scan: str) -> Path | None:
        for base in (self.root / scan, self.root / scan / scan / scan):
            if (base / "blended_images").is_dir() and (base / "cams" / "pair.txt").is_file():
                return base
        return None

    def read_view(self, sample: SampleRef, view: int, with_depth: bool) -> ViewData:
        base = self.bases[sample.scene]
        image = read_image(base / "blended_images" / f"{view:08d}.jpg")
        cam = _cam(str(base / "cams" / f"{view:08d}_cam.txt"))
        out = ViewData(image, cam.K.copy(), cam.T.copy())
        if with_depth:
            depth = _read_depth(base / "rendered_depth_maps" / f"{view:08d}.pfm")
            out.depth, out.mask = _fit(depth, depth > 0, image.shape[:2])
        return out

    def depth_range(self, sample: SampleRef) -> tuple[float, float]:
        cam = _cam(str(self.bases[sample.scene] / "cams" / f"{sample.ref:08d}_cam.txt"))
        return official_depth_range(cam, self.num_depths, self.interval_scale)


# ----------------------------------------------------------------------------- synthetic

_SYNTHETIC_LAYOUT = """    images/0000.png ...          (an `mvsrecon synthetic` workspace, or a folder of them)
    sparse/                      COLMAP model of the true cameras
    gt/depth/0000.png.pfm ...    z-depth, 0 = none
    gt/scene.json"""


class SyntheticTrainingSet(TrainingSet):
    """`mvsrecon synthetic` scenes; samples = every view with at least one source."""

    kind = "synthetic"
    default_source_pool = 6

    def __init__(self, root: str | Path, scans: Sequence[str] | str | None = None):
        super().__init__(root)
        from ..scene.importer import import_workspace
        from ..scene.prepare import PrepareConfig, prepare_scene

        if not self.root.is_dir():
            raise InputError("dataset folder not found", self.root, "check data.root / --data")
        names = read_scan_list(scans, self.root)
        if names is None:
            if (self.root / "gt" / "scene.json").is_file():
                names = ["."]
            else:
                names = sorted(d.name for d in self.root.iterdir() if (d / "gt" / "scene.json").is_file())
        if not names:
            raise _layout_error("synthetic", self.root, _SYNTHETIC_LAYOUT, "no gt/scene.json")
        self.views: dict[str, list] = {}
        self.folders: dict[str, Path] = {}
        for name in names:
            folder = (self.root / name).resolve()
            if not (folder / "gt" / "scene.json").is_file():
                raise _layout_error("synthetic", folder, _SYNTHETIC_LAYOUT, "no gt/scene.json")
            scene = import_workspace(folder)
            prepare_scene(scene, PrepareConfig(num_src=10))
            self.views[name], self.folders[name] = scene.views, folder
            for i, v in enumerate(scene.views):
                if v.sources:
                    self.samples.append(SampleRef(name, i, tuple(s for s, _ in v.sources)))

    def read_view(self, sample: SampleRef, view: int, with_depth: bool) -> ViewData:
        v = self.views[sample.scene][view]
        out = ViewData(read_image(v.image_path), v.K.copy(), v.T.copy())
        if with_depth:
            depth = _read_depth(self.folders[sample.scene] / "gt" / "depth" / f"{v.name}.pfm")
            out.depth, out.mask = _fit(depth, depth > 0, out.image.shape[:2])
        return out

    def depth_range(self, sample: SampleRef) -> tuple[float, float]:
        near, far = self.views[sample.scene][sample.ref].depth_range
        return float(near), float(far)


def open_training_set(kind: str, root: str | Path, *, scans: Sequence[str] | str | None = None,
                      lights: Sequence[int] | None = None, num_depths: int = 192,
                      interval_scale: float = 1.06) -> TrainingSet:
    """The reader of ``kind`` (dtu, blended, synthetic) for ``root``; WorkspaceError naming the expected layout."""
    if kind == "dtu":
        return DTUTrainingSet(root, scans, lights, num_depths, interval_scale)
    if kind == "blended":
        return BlendedTrainingSet(root, scans, num_depths, interval_scale)
    if kind == "synthetic":
        return SyntheticTrainingSet(root, scans)
    raise InputError(f"unknown dataset kind {kind!r}", fix="use dtu, blended or synthetic")
