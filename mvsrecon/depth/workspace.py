"""The depth workspace on disk: what the depth stage writes and fusion (or anyone) reads.

A depth workspace ROOT holds

* ``scene.json`` (+ ``scene.npz``): the scene as the depth maps see it (sizes and K after
  ``max_size``), each view with its full ranked source list (a consumer cuts it to its count);
* per view NAME (the image's file name): ``depth/NAME.pfm`` (z-depth, 0 = invalid),
  ``confidence/NAME.pfm`` (in [0, 1]), ``normal/NAME.pfm`` (unit normals in the camera frame),
  the same depth and normals in COLMAP's layout (``stereo/depth_maps/NAME.photometric.bin``,
  ``stereo/normal_maps/NAME.photometric.bin``), previews ``preview/NAME.depth.png`` and
  ``preview/NAME.conf.png``, and ``views/NAME.json``: the view's record (estimator, settings,
  depth range, sources used, time, the sha256 of every file above), written last;
* what COLMAP's ``stereo_fusion`` needs besides: ``stereo/fusion.cfg``, ``stereo/patch-match.cfg``
  and, when ROOT has none of its own, ``sparse/`` and ``images/``;
* ``stage.json``, the depth stage's marker.

Reading needs only ``scene.json`` and ``depth/`` (confidence and normal maps are optional), so
workspaces written by other code (the GT fixture of :mod:`mvsrecon.synthetic.gt_workspace`)
read the same way.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import InputError, WorkspaceError
from ..scene.model import Scene, View
from ..utils.files import sha256_file

SCENE = "scene.json"
RUN_INFER = "run `mvsrecon infer WORKSPACE` first (or pass the --out folder it wrote)"


def depth_path(root: str | Path, name: str) -> Path:
    return Path(root) / "depth" / f"{name}.pfm"


def confidence_path(root: str | Path, name: str) -> Path:
    return Path(root) / "confidence" / f"{name}.pfm"


def normal_path(root: str | Path, name: str) -> Path:
    return Path(root) / "normal" / f"{name}.pfm"


def view_paths(root: str | Path, name: str) -> dict[str, Path]:
    """Every file the depth stage writes for view ``name``, its record excluded."""
    root = Path(root)
    return {
        "depth": depth_path(root, name),
        "confidence": confidence_path(root, name),
        "normal": normal_path(root, name),
        "colmap_depth": root / "stereo" / "depth_maps" / f"{name}.photometric.bin",
        "colmap_normal": root / "stereo" / "normal_maps" / f"{name}.photometric.bin",
        "preview_depth": root / "preview" / f"{name}.depth.png",
        "preview_confidence": root / "preview" / f"{name}.conf.png",
    }


def record_path(root: str | Path, name: str) -> Path:
    return Path(root) / "views" / f"{name}.json"


def image_file(view: View, root: str | Path) -> Path:
    """The image of ``view``: its ``image_path`` when absolute or found, else relative to ``root``."""
    p = Path(view.image_path)
    if p.is_absolute() or p.exists():
        return p
    return Path(root) / p


# ----------------------------------------------------------------------------- reading


def load(root: str | Path) -> Scene:
    """The scene of the depth workspace ``root``, or a WorkspaceError saying what to run."""
    from ..scene.io import load_scene_json

    root = Path(root)
    if not root.is_dir():
        raise WorkspaceError("the depth workspace folder does not exist", root, RUN_INFER)
    if not (root / SCENE).is_file():
        raise WorkspaceError(f"this folder is not a depth workspace (no {SCENE})", root, RUN_INFER)
    scene = load_scene_json(root / SCENE)
    if scene.root is None:
        scene.root = root
    return scene


def views_with_depth(scene: Scene, root: str | Path) -> list[int]:
    """Indices of the views that have a depth map; a WorkspaceError when none has."""
    have = [i for i, v in enumerate(scene.views) if depth_path(root, v.name).is_file()]
    if not have:
        raise WorkspaceError(
            f"no depth maps in this workspace (none of the {len(scene.views)} views has depth/NAME.pfm)",
            Path(root) / "depth", RUN_INFER)
    return have


def depth_stage_hash(root: str | Path) -> str | None:
    """The config hash of the depth stage that made ``root``'s maps (None without its marker)."""
    from ..stage import read_marker

    return (read_marker(root) or {}).get("config_hash")


def _stat(path: Path) -> list[int]:
    st = path.stat()
    return [st.st_size, st.st_mtime_ns]


def view_is_done(root: str | Path, name: str, stage_hash: str) -> bool:
    """True when ``views/NAME.json`` matches ``stage_hash`` and every file it lists is intact.

    A file whose size and modification time are the ones recorded is trusted (reading every map
    again on each resume would cost as much as a fusion); any other file is hashed, so a file
    truncated, rewritten or copied without its times is checked against its recorded sha256.
    """
    try:
        rec = json.loads(record_path(root, name).read_text())
    except (OSError, ValueError):
        return False
    if rec.get("config_hash") != stage_hash:
        return False
    stats = rec.get("stat", {})
    for rel, digest in rec.get("files", {}).items():
        path = Path(root) / rel
        if not path.is_file():
            return False
        if stats.get(rel) != _stat(path) and sha256_file(path) != digest:
            return False
    return bool(rec.get("files"))


# ----------------------------------------------------------------------------- writing


def write_scene(root: str | Path, scene: Scene) -> None:
    """Write ``scene.json`` (creating ``root``; InputError when it cannot be created)."""
    from ..scene.io import save_scene_json

    root = Path(root)
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"cannot create the output folder: {e.strerror}", root,
                         "choose a writable output folder") from e
    save_scene_json(scene, root / SCENE)


def colorize(values: np.ndarray, lo: float, hi: float, valid: np.ndarray | None = None) -> np.ndarray:
    """(H,W) floats -> (H,W,3) uint8 RGB with a turbo colour map over [lo, hi]; invalid = black."""
    import cv2

    span = max(hi - lo, 1e-12)
    u8 = np.clip((values - lo) / span * 255.0, 0, 255).astype(np.uint8)
    rgb = cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)[..., ::-1].copy()
    if valid is not None:
        rgb[~valid] = 0
    return rgb


def write_view(root: str | Path, view: View, depth: np.ndarray, confidence: np.ndarray, normal: np.ndarray,
               record: dict) -> None:
    """Write every file of one view atomically: depth (H,W), confidence (H,W) and normal (H,W,3)
    maps in both formats, the previews, and last ``record`` with the files' checksums added."""
    from ..io.atomic import write_json_atomic
    from ..io.colmap_dense import write_colmap_array
    from ..io.images import write_image
    from ..io.pfm import write_pfm

    root = Path(root)
    paths = view_paths(root, view.name)
    write_pfm(paths["depth"], depth)
    write_pfm(paths["confidence"], confidence)
    write_pfm(paths["normal"], normal)
    write_colmap_array(paths["colmap_depth"], depth)
    write_colmap_array(paths["colmap_normal"], normal)
    valid = depth > 0
    lo, hi = (view.depth_range if view.depth_range else (float(depth[valid].min(initial=0)),
                                                         float(depth[valid].max(initial=1))))
    write_image(paths["preview_depth"], colorize(depth, lo, hi, valid))
    write_image(paths["preview_confidence"], colorize(confidence, 0.0, 1.0))
    record = {**record, "files": {str(p.relative_to(root)): sha256_file(p) for p in paths.values()},
              "stat": {str(p.relative_to(root)): _stat(p) for p in paths.values()},
              "valid_fraction": float(valid.mean())}
    write_json_atomic(record_path(root, view.name), record)


def write_colmap_workspace(root: str | Path, scene: Scene, names: list[str], num_src: int,
                           image: Callable[[int], np.ndarray]) -> None:
    """Make ``root`` a COLMAP dense workspace that COLMAP's ``stereo_fusion`` accepts.

    Writes ``stereo/fusion.cfg`` (the views ``names``, which have depth maps) and
    ``stereo/patch-match.cfg`` (each of those views' first ``num_src`` sources); when ``root``
    has no ``sparse/`` of its own, the COLMAP model of the depth maps' cameras; and every image
    that is not already ``images/NAME``, from ``image(view index)`` (H,W,3) at the view's size.
    """
    from ..io.atomic import write_text_atomic
    from ..scene.colmap import write_colmap_model
    from ..io.images import write_image

    root = Path(root)
    write_text_atomic(root / "stereo" / "fusion.cfg", "".join(f"{n}\n" for n in names))
    write_text_atomic(root / "stereo" / "patch-match.cfg", "".join(
        f"{v.name}\n{', '.join(scene.views[s].name for s, _ in v.sources[:num_src])}\n"
        for v in scene.views if v.name in names))
    if not (root / "sparse").is_dir():
        # COLMAP's MVS code lifts pixel (col, row) through K as is (integer pixel centres, like us),
        # while the model writer adds the 0.5 of COLMAP's SfM convention: take it off here so that
        # stereo_fusion reprojects our depth maps exactly
        shift = np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
        write_colmap_model(Scene(views=[replace(v, K=v.K - shift) for v in scene.views], points=scene.points,
                                 point_colors=scene.point_colors), root / "sparse")
    for k, v in enumerate(scene.views):
        target = root / "images" / v.name
        if v.image_path.resolve() != target.resolve() and not target.is_file():
            write_image(target, image(k))
