"""The ``synthetic`` stage: render a scene into a workspace with its exact ground truth.

::

    out/
      images/<name>.png             rendered views (RGB, adaptive 2x2 supersampling)
      sparse/                       COLMAP binary model: true PINHOLE cameras and poses, sparse
                                    surface points with their (truly visible) observations
      gt/depth/<name>.pfm           z-depth (H,W) float32, 0 where no surface   (<name> = "0000.png")
      gt/normal/<name>.pfm          world-frame unit normals (H,W,3) float32, facing the camera
      gt/mesh.ply                   the scene's surfaces as a triangle mesh (same world frame)
      gt/scene.json                 seed, size, views, kind, extent, cameras, light, primitives
      stage.json                    the marker (written last)

``extent`` is the diagonal of the axis-aligned bounding box of all surface points seen by
at least one view (the back-projected GT depth pixels of every view).
"""
from __future__ import annotations

import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError, WorkspaceError
from ..io.atomic import write_json_atomic
from ..scene.colmap import write_colmap_model
from ..io.images import write_image
from ..io.pfm import write_pfm
from ..io.ply import write_mesh_ply
from ..stage import MARKER, Progress, check_stage, emit, write_marker
from ..scene.model import Scene
from .mesh import scene_mesh
from .render import render_view
from .scene import KINDS, build_scene
from .sparse import sample_points

STAGE = "synthetic"
GENERATOR_VERSION = 1
"""Bump when the same config would render different outputs (keeps old markers honest)."""
_OURS = {"images", "sparse", "gt", MARKER}
_NAME = re.compile(r"^\d{4}\.png$")

EXTENT_DEFINITION = ("diagonal of the axis-aligned bounding box of all surface points seen by at least "
                     "one view (every view's GT depth pixels, back-projected)")


@dataclass
class SyntheticConfig:
    """What determines a synthetic scene (all outputs are a pure function of it)."""

    seed: int = 0
    """Random seed: object placement, textures, camera jitter."""
    views: int = 10
    """Number of cameras."""
    width: int = 320
    height: int = 240
    kind: str = "objects"
    """Scene layout: objects | room | facade | street (grows with views: 1 m between cameras) | relief
    (a facade with deep window recesses)."""
    supersample: int = 2
    """Colour supersamples per pixel side at silhouettes and creases."""
    points_per_view: int = 400
    """Sparse points sampled from each view (kept if seen by two or more views)."""
    version: int = GENERATOR_VERSION


@dataclass
class SyntheticSummary:
    """What the synthetic stage rendered (also the ``summary`` of its ``stage.json``)."""

    views: int = 0
    size: str = ""
    """WIDTHxHEIGHT in pixels."""
    points: int = 0
    """Sparse points in ``sparse/``, seen ``observations`` times in all."""
    observations: int = 0
    faces: int = 0
    """Triangles of ``gt/mesh.ply``."""
    extent: float = 0.0
    seconds: float = 0.0


def _check_folder(out: Path) -> None:
    """Refuse to render into a folder that holds anything that is not ours."""
    if not out.exists():
        return
    if not out.is_dir():
        raise InputError("the output path is a file, not a folder", out, "choose a folder name")
    foreign = sorted(p.name for p in out.iterdir() if p.name not in _OURS and not p.name.startswith("."))
    images = out / "images"
    if images.is_dir():
        foreign += sorted(f"images/{p.name}" for p in images.iterdir()
                          if not _NAME.match(p.name) and not p.name.startswith("."))
    if foreign:
        raise WorkspaceError(
            f"the output folder is not empty and is not a synthetic scene (found: {', '.join(foreign[:5])})",
            out, "choose a new or empty output folder")


def _seen_extent(depths: list[np.ndarray], views) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box (min (3,), max (3,)) of every view's back-projected GT depth pixels."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for d, v in zip(depths, views):
        valid = d > 0
        if not valid.any():
            continue
        H, W = d.shape
        Ki = np.linalg.inv(v.K)
        z = d.astype(np.float64)
        cx = (Ki[0, 0] * np.arange(W) + Ki[0, 2])[None, :] + Ki[0, 1] * np.arange(H)[:, None]  # H,W
        cy = np.broadcast_to((Ki[1, 1] * np.arange(H) + Ki[1, 2])[:, None], (H, W))
        c = v.center
        for k in range(3):  # world = C + z * R^T [cx, cy, 1]
            comp = (c[k] + z * (v.R[0, k] * cx + v.R[1, k] * cy + v.R[2, k]))[valid]
            lo[k], hi[k] = min(lo[k], comp.min()), max(hi[k], comp.max())
    return lo, hi


def _primitive_json(p) -> dict:
    out = {"type": type(p).__name__.lower(), "name": p.name, "material": p.material}
    for key in ("center", "u", "v", "half", "radius", "half_height", "rot"):
        if hasattr(p, key):
            val = getattr(p, key)
            out[key] = np.asarray(val).tolist() if isinstance(val, np.ndarray) else float(val)
    return out


def run_synthetic(conf: SyntheticConfig, out: str | Path, *, overwrite: bool = False,
                  progress: Progress | None = None) -> SyntheticSummary:
    """Render the synthetic scene ``conf`` into the workspace ``out`` (layout: module docstring).

    Same config already complete there: nothing is done. Another config: StageConfigError
    unless ``overwrite``. A folder holding anything else: WorkspaceError.
    """
    out = Path(out)
    if conf.kind not in KINDS:
        raise InputError(f"unknown synthetic scene kind '{conf.kind}'", fix=f"use one of: {', '.join(KINDS)}")
    state = check_stage(out, STAGE, conf, overwrite=overwrite)
    if state.done:
        summary = state.summary(SyntheticSummary)
        emit(progress, STAGE, "end", status="skipped", summary=summary)
        return summary
    _check_folder(out)
    scene = build_scene(conf.seed, conf.views, (conf.width, conf.height), conf.kind)
    start = time.perf_counter()
    for sub in ("images", "sparse", "gt"):  # ours (checked above): start clean, no stale views
        shutil.rmtree(out / sub, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    write_marker(out, STAGE, conf, complete=False)

    images, depths = [], []
    emit(progress, STAGE, "start", f"{conf.kind} views", total=len(scene.views))
    for v in scene.views:
        rgb, depth, normal = render_view(scene, v, ss=conf.supersample)
        v.image_path = out / "images" / v.name
        write_image(v.image_path, rgb)
        write_pfm(out / "gt" / "depth" / f"{v.name}.pfm", depth)
        write_pfm(out / "gt" / "normal" / f"{v.name}.pfm", normal)
        valid = depth[depth > 0]
        v.depth_range = (float(valid.min()), float(valid.max())) if len(valid) else None
        images.append(rgb)
        depths.append(depth)
        emit(progress, STAGE, "item", v.name, "done")

    lo, hi = _seen_extent(depths, scene.views)
    extent = float(np.linalg.norm(hi - lo))
    rng = np.random.default_rng([conf.seed, 11])
    points, colours, obs = sample_points(scene, images, conf.points_per_view, rng)
    for i, v in enumerate(scene.views):
        v.point_ids = np.nonzero(obs[:, i])[0].astype(np.int64)
    model = Scene(views=scene.views, points=points, point_colors=colours, root=out)
    write_colmap_model(model, out / "sparse", binary=True)

    verts, faces, tol = scene_mesh(scene)
    write_mesh_ply(out / "gt" / "mesh.ply", verts, faces)

    info = {
        "seed": conf.seed, "views": conf.views, "size": [conf.width, conf.height], "kind": conf.kind,
        "generator_version": GENERATOR_VERSION,
        "extent": extent, "extent_definition": EXTENT_DEFINITION,
        "seen_bbox": [lo.tolist(), hi.tolist()],
        "conventions": "K: top-left pixel centre at (0,0); T: world-to-camera 4x4; depth: z-depth, 0 = none; "
                       "normals: world frame, unit, facing the camera, 0 = none; world z up",
        "depth_file": "gt/depth/<image name>.pfm", "normal_file": "gt/normal/<image name>.pfm",
        "mesh": {"file": "gt/mesh.ply", "vertices": len(verts), "faces": len(faces), "tolerance": tol},
        "sparse": {"points": len(points), "observations": int(obs.sum())},
        "light": scene.light.tolist(), "ambient": scene.ambient, "hfov_deg": scene.info["hfov_deg"],
        "cameras": [{"name": v.name, "image": f"images/{v.name}", "width": v.width, "height": v.height,
                     "K": v.K.tolist(), "T": v.T.tolist(), "center": v.center.tolist(),
                     "depth_range": v.depth_range} for v in scene.views],
        "primitives": [_primitive_json(p) for p in scene.primitives],
    }
    write_json_atomic(out / "gt" / "scene.json", info)
    summary = SyntheticSummary(views=conf.views, size=f"{conf.width}x{conf.height}", points=len(points),
                               observations=int(obs.sum()), faces=len(faces), extent=round(extent, 4),
                               seconds=round(time.perf_counter() - start, 2))
    write_marker(out, STAGE, conf, summary=summary)
    emit(progress, STAGE, "end", status="done", summary=summary)
    return summary
