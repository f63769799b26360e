"""Loading and saving whole scenes.

* :func:`load_scene` reads a scene from the folder layouts the io readers know (MVSNet
  folder, COLMAP sparse model plus its image folder, our own ``scene.json``).
* :func:`save_scene_json` / :func:`load_scene_json` are the cache format between stages:
  ``NAME.json`` holds the views (name, image_path, size, K, T, depth_range, sources,
  camera_id); sparse points and per-view point ids, when the scene has them, go to the
  sibling ``NAME.npz``, whose sha256 the JSON records (a stale or damaged npz is refused).
  Image paths are stored as given (absolute paths stay absolute).
"""
from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FormatError, InputError, WorkspaceError
from ..io.atomic import write_bytes_atomic, write_json_atomic
from .model import Scene, View

SCENE_FORMAT = "mvsrecon.scene"
SCENE_VERSION = 1


def load_scene(path: str | Path, image_dir: str | Path | None = None) -> Scene:
    """Load a scene from ``path``:

    * a ``.json`` file written by :func:`save_scene_json`, or a folder holding ``scene.json``;
    * an MVSNet folder (``cams/`` and ``pair.txt``);
    * a COLMAP sparse model folder (``cameras``, ``images``, ``points3D`` .bin/.txt), which
      needs ``image_dir``, the folder of the (undistorted) images it describes.
    """
    path = Path(path)
    if not path.exists():
        raise InputError("scene path not found", path,
                         "pass an MVSNet folder, a COLMAP sparse model folder or a scene.json")
    if path.is_file():
        if path.suffix.lower() == ".json":
            return load_scene_json(path)
        raise WorkspaceError("not a scene file (expected a .json written by mvsrecon)", path,
                             "pass an MVSNet folder, a COLMAP sparse model folder or a scene.json")
    if (path / "cams").is_dir() and (path / "pair.txt").is_file():
        from .mvsnet import load_mvsnet_scene  # noqa: PLC0415

        return load_mvsnet_scene(path)
    from ..io.colmap_model import model_format, read_colmap_model  # noqa: PLC0415
    from .colmap import scene_from_reconstruction  # noqa: PLC0415

    if model_format(path):
        if image_dir is None:
            raise InputError("a COLMAP sparse model needs the folder of its images", path,
                             "pass image_dir (for an undistorted workspace: its images/ folder)")
        scene = scene_from_reconstruction(read_colmap_model(path), image_dir)
        scene.root = path
        return scene
    if (path / "scene.json").is_file():
        return load_scene_json(path / "scene.json")
    raise WorkspaceError(
        "not a scene folder: no MVSNet layout (cams/ + pair.txt), COLMAP model "
        "(cameras/images/points3D .bin or .txt) or scene.json", path,
        "pass an MVSNet folder, a COLMAP sparse model folder (e.g. sparse/0) with its image "
        "folder, or a folder written by mvsrecon")


# --------------------------------------------------------------------------- JSON cache

def _view_to_dict(view: View) -> dict[str, Any]:
    return {
        "name": view.name,
        "image_path": str(view.image_path),
        "width": int(view.width),
        "height": int(view.height),
        "K": view.K.tolist(),
        "T": view.T.tolist(),
        "depth_range": None if view.depth_range is None else [float(d) for d in view.depth_range],
        "sources": [[int(i), float(s)] for i, s in view.sources],
        "camera_id": None if view.camera_id is None else int(view.camera_id),
    }


def _points_npz(scene: Scene) -> bytes | None:
    has_ids = [v.point_ids is not None for v in scene.views]
    if scene.points is None and not any(has_ids):
        return None
    arrays: dict[str, np.ndarray] = {}
    if scene.points is not None:
        arrays["points"] = np.asarray(scene.points, dtype=np.float64).reshape(-1, 3)
    if scene.point_colors is not None:
        arrays["point_colors"] = np.asarray(scene.point_colors, dtype=np.uint8).reshape(-1, 3)
    ids = [np.zeros(0, np.int64) if v.point_ids is None else np.asarray(v.point_ids, np.int64).ravel()
           for v in scene.views]
    arrays["point_ids"] = np.concatenate(ids) if ids else np.zeros(0, np.int64)
    arrays["point_ids_offsets"] = np.cumsum([0] + [len(i) for i in ids]).astype(np.int64)
    arrays["point_ids_present"] = np.array(has_ids, dtype=bool)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def save_scene_json(scene: Scene, path: str | Path) -> Path:
    """Write ``scene`` to ``path`` (JSON) and, if it has points or point ids, ``path``.npz.

    Both writes are atomic; the npz is written first and the JSON records its sha256.
    """
    path = Path(path)
    npz = _points_npz(scene)
    points_file = None
    if npz is not None:
        points_file = path.with_suffix(".npz").name
        write_bytes_atomic(path.with_suffix(".npz"), npz)
    doc = {
        "format": SCENE_FORMAT,
        "version": SCENE_VERSION,
        "root": None if scene.root is None else str(scene.root),
        "num_points": None if scene.points is None else int(len(scene.points)),
        "points_file": points_file,
        "points_sha256": None if npz is None else hashlib.sha256(npz).hexdigest(),
        "views": [_view_to_dict(v) for v in scene.views],
    }
    return write_json_atomic(path, doc)


def _view_from_dict(d: dict[str, Any], number: int, path: Path) -> View:
    try:
        depth_range = d.get("depth_range")
        return View(name=str(d["name"]), image_path=Path(d["image_path"]), width=int(d["width"]),
                    height=int(d["height"]), K=np.array(d["K"], dtype=np.float64),
                    T=np.array(d["T"], dtype=np.float64),
                    depth_range=None if depth_range is None else (float(depth_range[0]),
                                                                  float(depth_range[1])),
                    sources=[(int(i), float(s)) for i, s in d.get("sources", [])],
                    camera_id=None if d.get("camera_id") is None else int(d["camera_id"]))
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise FormatError(f"scene file: view {number} is malformed ({type(e).__name__}: {e})",
                          path, "the file is damaged: re-run the stage that wrote it") from e


def load_scene_json(path: str | Path) -> Scene:
    """Read a scene written by :func:`save_scene_json` (and its npz, if it names one)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError as e:
        raise InputError("scene file not found", path) from e
    except OSError as e:
        raise InputError(f"cannot read scene file: {e.strerror}", path) from e
    except ValueError as e:
        raise FormatError(f"scene file is not valid JSON ({e})", path,
                          "the file is damaged: re-run the stage that wrote it") from e
    if not isinstance(doc, dict) or doc.get("format") != SCENE_FORMAT:
        raise FormatError("not an mvsrecon scene file", path)
    if doc.get("version") != SCENE_VERSION:
        raise FormatError(f"scene file version {doc.get('version')} is not supported "
                          f"(this mvsrecon reads version {SCENE_VERSION})", path,
                          "re-run the stage that wrote it with this mvsrecon")
    views = [_view_from_dict(d, i, path) for i, d in enumerate(doc.get("views") or [])]
    for i, v in enumerate(views):
        if any(not 0 <= s < len(views) for s, _ in v.sources):
            raise FormatError(f"scene file: view {i} has a source index outside 0..{len(views) - 1}", path)
    scene = Scene(views=views, root=None if doc.get("root") is None else Path(doc["root"]))
    if doc.get("points_file"):
        _load_points(scene, path.parent / doc["points_file"], doc)
    return scene


def _load_points(scene: Scene, npz_path: Path, doc: dict[str, Any]) -> None:
    fix = "the points file is missing or from another run: re-run the stage that wrote the scene"
    try:
        data = npz_path.read_bytes()
    except OSError as e:
        raise FormatError("scene points file is missing or unreadable", npz_path, fix) from e
    if doc.get("points_sha256") and hashlib.sha256(data).hexdigest() != doc["points_sha256"]:
        raise FormatError("scene points file does not match its scene file (checksum differs)",
                          npz_path, fix)
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (ValueError, OSError, zipfile.BadZipFile) as e:
        raise FormatError(f"scene points file is not a valid npz ({e})", npz_path, fix) from e
    if "points" in arrays:
        scene.points = arrays["points"].astype(np.float64).reshape(-1, 3)
        if doc.get("num_points") not in (None, len(scene.points)):
            raise FormatError(f"scene points file holds {len(scene.points)} points, the scene file "
                              f"says {doc['num_points']}", npz_path, fix)
    if "point_colors" in arrays:
        scene.point_colors = arrays["point_colors"].astype(np.uint8).reshape(-1, 3)
    offsets, present = arrays.get("point_ids_offsets"), arrays.get("point_ids_present")
    ids = arrays.get("point_ids")
    if offsets is None or present is None or ids is None or len(present) != len(scene.views) \
            or len(offsets) != len(scene.views) + 1:
        raise FormatError("scene points file does not match the views of its scene file", npz_path, fix)
    for i, view in enumerate(scene.views):
        if present[i]:
            view.point_ids = ids[offsets[i]:offsets[i + 1]].astype(np.int64)
