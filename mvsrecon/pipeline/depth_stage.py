"""The depth stage: one depth estimator over every view of a scene, cached per view, resumable.

``run_depth(conf, scene, out)`` writes, for every reference view NAME (the image's file name):

* ``depth/NAME.pfm`` (z-depth, 0 = invalid), ``confidence/NAME.pfm`` (in [0, 1]) and
  ``normal/NAME.pfm`` (unit normals in the camera frame);
* the same depth and normals in COLMAP's layout, ``stereo/depth_maps/NAME.photometric.bin`` and
  ``stereo/normal_maps/NAME.photometric.bin``, so COLMAP's ``stereo_fusion`` runs on them;
* colour-mapped previews ``preview/NAME.depth.png`` and ``preview/NAME.conf.png``;
* ``views/NAME.json``: estimator, settings, depth range, sources used, time, and the sha256 of
  every file above. It is written last, so a view counts as done only when its record exists,
  matches the stage config and every file still has the recorded checksum (a file left corrupt
  by a crash is detected and the view redone).

``scene.json`` (the scene as the depth maps see it: sizes and K after ``max_size``) is written
first, the stage marker ``stage.json`` last. Views are independent: ``shard=(i, n)`` processes
every n-th view, so n machines can share one output folder.
"""
from __future__ import annotations

import hashlib
import json
import time
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from ..config import config_hash
from ..depth.base import DepthEstimator, DepthResult, ViewData
from ..geometry.warp import resize_intrinsics
from ..errors import EstimationError, InputError, MvsreconError
from ..io.atomic import atomic_path, write_json_atomic
from ..scene.model import Scene, View
from ..stage import check_stage, write_marker

STAGE = "depth"


@dataclass
class DepthConfig:
    """Options of the depth stage that determine its outputs (hashed into stage.json)."""

    estimator: str = "auto"
    """Depth estimator: auto (MVSFormer when weights are installed, else planesweep),
    mvsformer, mvsformer-p or planesweep."""
    num_src: int = 10
    """Number of ranked source views per reference view."""
    max_size: int | None = None
    """Cap on the longer image side (K scaled with it); None = native resolution."""
    estimator_settings: dict[str, Any] = field(default_factory=dict)
    """Settings reported by the resolved estimator (filled in by run_depth)."""


# ----------------------------------------------------------------------------- images


def scaled_camera(view: View, max_size: int | None) -> tuple[int, int, np.ndarray]:
    """(width, height, K) of ``view`` after capping its longer side at ``max_size``.

    Scaling maps pixel centres ``x -> s (x + 0.5) - 0.5`` (top-left pixel centre at 0), so
    ``fx, fy`` scale by ``s`` and ``c -> s (c + 0.5) - 0.5``. Sizes round to the nearest pixel and
    ``s`` is the per-axis ratio of the new to the old size.
    """
    w, h = view.width, view.height
    if not max_size or max(w, h) <= max_size:
        return w, h, view.K.copy()
    s = max_size / max(w, h)
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    return nw, nh, resize_intrinsics(torch.from_numpy(view.K), (w, h), (nw, nh)).numpy()


class ImageCache:
    """Loads view images on demand, resized to the stage's sizes, keeping at most ``capacity``.

    Memory stays bounded in the workspace size: a 500-view scene holds no more images than a
    50-view one.
    """

    def __init__(self, scene: Scene, capacity: int = 24):
        self.scene = scene
        self.capacity = max(1, capacity)
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()

    def image(self, index: int) -> np.ndarray:
        """(H,W,3) uint8 RGB of view ``index`` at its scene size."""
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        from ..io.images import read_image

        view = self.scene.views[index]
        img = read_image(view.image_path)
        if img.shape[:2] != (view.height, view.width):
            import cv2

            img = cv2.resize(img, (view.width, view.height), interpolation=cv2.INTER_AREA)
        self._cache[index] = img
        while len(self._cache) > self.capacity:
            self._cache.popitem(last=False)
        return img

    def view_data(self, index: int) -> ViewData:
        view = self.scene.views[index]
        return ViewData(image=self.image(index), K=view.K, T=view.T, name=view.name)


class LazySources(Sequence[ViewData]):
    """The ranked sources of one reference as a sequence that loads each image on access."""

    def __init__(self, cache: ImageCache, indices: Sequence[int]):
        self.cache, self.indices = cache, list(indices)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return LazySources(self.cache, self.indices[i])
        return self.cache.view_data(self.indices[i])


def scale_scene(scene: Scene, max_size: int | None, num_src: int) -> Scene:
    """A copy of ``scene`` with sizes and K capped at ``max_size`` and sources cut to ``num_src``."""
    views = []
    for v in scene.views:
        w, h, K = scaled_camera(v, max_size)
        views.append(replace(v, width=w, height=h, K=K, sources=list(v.sources[:num_src])))
    return Scene(views=views, points=scene.points, point_colors=scene.point_colors, root=scene.root)


# ----------------------------------------------------------------------------- outputs


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def output_paths(out: Path, name: str) -> dict[str, Path]:
    """Every per-view output file of view ``name`` (the record ``views/NAME.json`` excluded)."""
    return {
        "depth": out / "depth" / f"{name}.pfm",
        "confidence": out / "confidence" / f"{name}.pfm",
        "normal": out / "normal" / f"{name}.pfm",
        "colmap_depth": out / "stereo" / "depth_maps" / f"{name}.photometric.bin",
        "colmap_normal": out / "stereo" / "normal_maps" / f"{name}.photometric.bin",
        "preview_depth": out / "preview" / f"{name}.depth.png",
        "preview_confidence": out / "preview" / f"{name}.conf.png",
    }


def record_path(out: Path, name: str) -> Path:
    return out / "views" / f"{name}.json"


def view_is_done(out: Path, name: str, stage_hash: str) -> bool:
    """True when ``views/NAME.json`` matches ``stage_hash`` and every file it lists is intact."""
    try:
        rec = json.loads(record_path(out, name).read_text())
    except (OSError, ValueError):
        return False
    if rec.get("config_hash") != stage_hash:
        return False
    for rel, digest in rec.get("files", {}).items():
        path = out / rel
        if not path.is_file() or _sha256(path) != digest:
            return False
    return bool(rec.get("files"))


def colorize(values: np.ndarray, lo: float, hi: float, valid: np.ndarray | None = None) -> np.ndarray:
    """(H,W) floats -> (H,W,3) uint8 RGB with a turbo colour map over [lo, hi]; invalid = black."""
    import cv2

    span = max(hi - lo, 1e-12)
    u8 = np.clip((values - lo) / span * 255.0, 0, 255).astype(np.uint8)
    rgb = cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)[..., ::-1].copy()
    if valid is not None:
        rgb[~valid] = 0
    return rgb


def sanitize(result: DepthResult) -> DepthResult:
    """Replace non-finite values by 0 and clamp confidence to [0,1]; depth <= 0 means invalid."""
    depth = np.nan_to_num(np.asarray(result.depth, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    depth[depth < 0] = 0
    conf = np.clip(np.nan_to_num(np.asarray(result.confidence, np.float32), nan=0.0), 0.0, 1.0)
    conf[depth <= 0] = 0
    normal = None
    if result.normal is not None:
        normal = np.nan_to_num(np.asarray(result.normal, np.float32), nan=0.0)
        normal[depth <= 0] = 0
    return DepthResult(depth=depth, confidence=conf, normal=normal, info=result.info)


def write_view_outputs(out: Path, view: View, result: DepthResult, record: dict) -> None:
    """Write every output of one view atomically, the record last."""
    from ..geometry.normals import normals_from_depth
    from ..io.colmap_dense import write_colmap_array
    from ..io.images import write_image
    from ..io.pfm import write_pfm

    result = sanitize(result)
    if result.normal is None:
        import torch

        result.normal = normals_from_depth(torch.from_numpy(result.depth),
                                           torch.from_numpy(view.K.astype(np.float32))).numpy()
    paths = output_paths(out, view.name)
    write_pfm(paths["depth"], result.depth)
    write_pfm(paths["confidence"], result.confidence)
    write_pfm(paths["normal"], result.normal)
    write_colmap_array(paths["colmap_depth"], result.depth)
    write_colmap_array(paths["colmap_normal"], result.normal)
    valid = result.depth > 0
    lo, hi = (view.depth_range if view.depth_range else (float(result.depth[valid].min(initial=0)),
                                                         float(result.depth[valid].max(initial=1))))
    write_image(paths["preview_depth"], colorize(result.depth, lo, hi, valid))
    write_image(paths["preview_confidence"], colorize(result.confidence, 0.0, 1.0))
    record = dict(record)
    record["files"] = {str(p.relative_to(out)): _sha256(p) for p in paths.values()}
    record["valid_fraction"] = float(valid.mean())
    write_json_atomic(record_path(out, view.name), record)


# ----------------------------------------------------------------------------- the stage


@dataclass
class DepthSummary:
    """What one call of run_depth did."""

    out: Path
    estimator: str
    done: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    failed: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0
    view_seconds: list[float] = field(default_factory=list)
    complete: bool = False


def _resolve_shard(shard: tuple[int, int] | None) -> tuple[int, int]:
    if shard is None:
        return 0, 1
    i, n = shard
    if n < 1 or not 0 <= i < n:
        raise InputError(f"invalid shard {i}/{n}", fix="use --shard i/n with 0 <= i < n, e.g. --shard 0/4")
    return i, n


def run_depth(conf: DepthConfig, scene: Scene, out: str | Path, *, estimator: DepthEstimator,
              overwrite: bool = False, shard: tuple[int, int] | None = None,
              cache_size: int = 24, progress: Callable[..., Any] | None = None) -> Path:
    """Estimate depth for every view of ``scene`` into ``out``; returns ``out``.

    ``estimator`` is already built (see :func:`mvsrecon.depth.factory.make_estimator`); its name
    and settings are recorded in ``conf`` and hashed, so a rerun with another estimator or other
    settings is refused unless ``overwrite``. ``progress`` is an optional callback
    ``progress(event, **info)`` (events: "start", "view", "end") used by the CLI to draw bars.
    """
    out = Path(out)
    conf = replace(conf, estimator=estimator.name, estimator_settings=dict(estimator.settings()))
    if conf.num_src < 1:
        raise InputError(f"--num-src must be at least 1 (got {conf.num_src})")
    i_shard, n_shard = _resolve_shard(shard)
    state = check_stage(out, STAGE, conf, overwrite=overwrite)
    summary = DepthSummary(out=out, estimator=estimator.name)
    if state.done:
        summary.reused = [v.name for v in scene.views]
        summary.complete = True
        if progress:
            progress("end", summary=summary)
        return out
    stage_hash = config_hash(conf)
    scaled = scale_scene(scene, conf.max_size, conf.num_src)
    _write_scene_json(out, scaled)
    cache = ImageCache(scaled, capacity=cache_size)
    mine = [k for k in range(len(scaled.views)) if k % n_shard == i_shard]
    t_start = time.perf_counter()
    if progress:
        progress("start", total=len(mine), estimator=estimator.name)
    for k in mine:
        view = scaled.views[k]
        if progress:
            progress("view", name=view.name, phase="begin")
        if not overwrite and view_is_done(out, view.name, stage_hash):
            summary.reused.append(view.name)
            if progress:
                progress("view", name=view.name, phase="reused")
            continue
        reason = _unusable(view)
        if reason:
            summary.skipped[view.name] = reason
            if progress:
                progress("view", name=view.name, phase="skipped")
            continue
        t0 = time.perf_counter()
        src_idx = [s for s, _ in view.sources]
        try:
            result = estimator.estimate(cache.view_data(k), LazySources(cache, src_idx), view.depth_range)
        except EstimationError as e:
            summary.failed[view.name] = e.message
            if progress:
                progress("view", name=view.name, phase="failed")
            continue
        seconds = time.perf_counter() - t0
        record = {
            "view": view.name, "config_hash": stage_hash, "estimator": estimator.name,
            "settings": conf.estimator_settings, "depth_range": list(view.depth_range),
            "sources": [scaled.views[s].name for s in src_idx], "seconds": round(seconds, 3),
            "size": [view.width, view.height], "info": _jsonable_info(result.info),
        }
        write_view_outputs(out, view, result, record)
        summary.done.append(view.name)
        summary.view_seconds.append(seconds)
        if progress:
            progress("view", name=view.name, phase="done", seconds=seconds)
    summary.seconds = time.perf_counter() - t_start
    # the marker vouches for the whole stage, so it is written only when every view is settled
    usable = [v for v in scaled.views if not _unusable(v)]
    if all(view_is_done(out, v.name, stage_hash) for v in usable) and usable:
        write_colmap_workspace(out, scaled, [v.name for v in usable], cache)
        write_marker(out, STAGE, conf, inputs={"scene": scene.root or ""}, summary={
            "views": len(scaled.views), "depth_maps": len(usable),
            "skipped": {v.name: _unusable(v) for v in scaled.views if _unusable(v)},
        })
        summary.complete = True
    if progress:
        progress("end", summary=summary)
    return out


def write_colmap_workspace(out: Path, scene: Scene, names: list[str], cache: ImageCache) -> None:
    """Make ``out`` a COLMAP dense workspace that COLMAP's ``stereo_fusion`` accepts.

    Writes ``stereo/fusion.cfg`` (the views with depth maps) and ``stereo/patch-match.cfg``
    (each view's sources); when ``out`` has no ``sparse/`` or ``images/`` of its own (``--out``
    outside the workspace, or ``--max-size``), also the COLMAP model of the depth maps' cameras
    and the images at the depth maps' size.
    """
    from ..io.atomic import write_text_atomic
    from ..scene.colmap import write_colmap_model
    from ..io.images import write_image

    write_text_atomic(out / "stereo" / "fusion.cfg", "".join(f"{n}\n" for n in names))
    write_text_atomic(out / "stereo" / "patch-match.cfg", "".join(
        f"{v.name}\n{', '.join(scene.views[s].name for s, _ in v.sources)}\n" for v in scene.views if v.name in names))
    images = out / "images"
    if not (out / "sparse").is_dir():
        # COLMAP's MVS code lifts pixel (col, row) through K as is (integer pixel centres, like us),
        # while the model writer adds the 0.5 of COLMAP's SfM convention: take it off here so that
        # stereo_fusion reprojects our depth maps exactly
        shift = np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
        write_colmap_model(Scene(views=[replace(v, K=v.K - shift) for v in scene.views], points=scene.points,
                                 point_colors=scene.point_colors), out / "sparse")
    for k, v in enumerate(scene.views):
        target = images / v.name
        if v.image_path.resolve() != target.resolve() and not target.is_file():
            write_image(target, cache.image(k))


def _unusable(view: View) -> str | None:
    """Why a view cannot get a depth map (no sources, no depth range), or None."""
    if not view.sources:
        return "no usable source views"
    if view.depth_range is None:
        return "no depth range"
    near, far = view.depth_range
    if not (np.isfinite(near) and np.isfinite(far)) or near <= 0 or far <= near:
        return f"invalid depth range {near:.4g}..{far:.4g}"
    return None


def _jsonable_info(info: dict) -> dict:
    try:
        json.dumps(info)
        return info
    except TypeError:
        return {k: (v if isinstance(v, (int, float, str, bool, type(None), list)) else str(v))
                for k, v in info.items()}


def _write_scene_json(out: Path, scene: Scene) -> None:
    from ..scene.io import save_scene_json

    path = out / "scene.json"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"cannot create the output folder: {e.strerror}", out,
                         "choose a writable output folder") from e
    save_scene_json(scene, path)


def load_depth_workspace(out: str | Path) -> Scene:
    """The scene that a depth stage folder holds (``scene.json``), or a clear error."""
    from ..scene.io import load_scene_json

    path = Path(out) / "scene.json"
    if not path.is_file():
        raise MvsreconError(f"no depth stage output here (missing {path.name})", out,
                            "run `mvsrecon infer WORKSPACE --out DIR` first and pass DIR")
    return load_scene_json(path)
