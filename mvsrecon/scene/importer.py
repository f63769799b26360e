"""Import an existing reconstruction as a Scene: the input side of ``mvsrecon infer``.

Accepted layouts (:func:`detect_workspace` says which one a folder is):

* ``colmap_dense`` - a COLMAP dense workspace from ``image_undistorter``: ``images/``,
  ``sparse/`` (the model files directly inside) and ``stereo/``;
* ``colmap_sparse`` - a COLMAP sparse model plus its photos: ``images/`` and ``sparse/`` or
  ``sparse/N/`` (the model folder itself may be given too: ``.../sparse/0``);
* ``mvsnet`` - an MVSNet folder: ``cams/``, ``pair.txt`` and ``images/``.

An SfM stage folder of ``mvsrecon sfm`` (``stage.json`` + ``dense/``) is read as its dense
workspace. Models whose cameras carry lens distortion are undistorted first with
pycolmap into ``undistorted/`` beside ``images/`` (or ``undistort_dir``), reused on the next
import; they are never treated as pinhole.
"""
from __future__ import annotations

import hashlib
import shutil
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError, SfMError, WorkspaceError
from .model import Scene

KINDS = ("colmap_dense", "colmap_sparse", "mvsnet")
UNDISTORT_STAGE = "undistort"


@dataclass
class Workspace:
    """Where the parts of a detected workspace are."""

    kind: str
    """One of :data:`KINDS`."""
    root: Path
    """The workspace folder (holding ``images/``)."""
    image_dir: Path
    model_dir: Path | None = None
    """The COLMAP model folder (None for MVSNet folders)."""


def _model_format(path: Path) -> str | None:
    from ..io.colmap_model import model_format  # noqa: PLC0415

    return model_format(path) if path.is_dir() else None


def _model_dirs(sparse: Path) -> list[Path]:
    """Model folders under ``sparse``: itself if it holds a model, else its sub-folders that do."""
    if _model_format(sparse):
        return [sparse]
    if not sparse.is_dir():
        return []
    return sorted((p for p in sparse.iterdir() if p.is_dir() and _model_format(p)), key=lambda p: p.name)


def _pick_model(dirs: list[Path]) -> Path:
    """The model with the largest images file (a proxy for the most registered images)."""
    def size(d: Path) -> int:
        return max(((d / f"images.{ext}").stat().st_size for ext in ("bin", "txt")
                    if (d / f"images.{ext}").is_file()), default=0)

    return max(dirs, key=size)


def _describe(path: Path) -> str:
    entries = sorted(p.name + ("/" if p.is_dir() else "") for p in path.iterdir())
    if not entries:
        return "the folder is empty"
    return "found: " + ", ".join(entries[:15]) + (" ..." if len(entries) > 15 else "")


def find_workspace(path: str | Path) -> Workspace:
    """Detect the layout of ``path`` (module docstring); WorkspaceError saying what is missing."""
    from ..stage import read_marker  # noqa: PLC0415

    path = Path(path)
    if not path.exists():
        raise InputError("workspace folder not found", path, "pass the folder of a reconstruction")
    if not path.is_dir():
        raise InputError("expected a workspace folder, got a file", path,
                         "pass the folder that holds images/ and sparse/ (or cams/ and pair.txt)")
    marker = read_marker(path)
    if marker and marker.get("stage") == "sfm" and (path / "dense").is_dir():
        if not marker.get("complete"):
            raise WorkspaceError("this SfM folder is unfinished", path,
                                 "rerun `mvsrecon sfm` with the same options to finish it")
        path = path / "dense"

    images = path / "images"
    if (path / "cams").is_dir() and (path / "pair.txt").is_file() and images.is_dir():
        return Workspace("mvsnet", path, images)
    if images.is_dir() and (path / "stereo").is_dir() and _model_format(path / "sparse"):
        return Workspace("colmap_dense", path, images, path / "sparse")
    dirs = _model_dirs(path / "sparse")
    if images.is_dir() and dirs:
        return Workspace("colmap_sparse", path, images, _pick_model(dirs))
    if _model_format(path):  # the model folder itself: .../sparse or .../sparse/0
        for root in (path.parent, path.parent.parent):
            if (root / "images").is_dir():
                return Workspace("colmap_sparse", root, root / "images", path)

    missing_dense = [n for n, ok in (("images/", images.is_dir()), ("stereo/", (path / "stereo").is_dir()),
                                     ("sparse/ with cameras, images, points3D", bool(_model_format(path / "sparse"))))
                     if not ok]
    missing_sparse = [n for n, ok in (("images/", images.is_dir()),
                                      ("sparse/ or sparse/0/ with cameras, images, points3D (.bin or .txt)",
                                       bool(dirs))) if not ok]
    missing_mvsnet = [n for n, ok in (("cams/", (path / "cams").is_dir()), ("pair.txt", (path / "pair.txt").is_file()),
                                      ("images/", images.is_dir())) if not ok]
    raise WorkspaceError(
        "not a workspace mvsrecon can read (" + _describe(path) + ")\n"
        f"  as a COLMAP dense workspace it lacks: {', '.join(missing_dense)}\n"
        f"  as a COLMAP sparse model + images it lacks: {', '.join(missing_sparse)}\n"
        f"  as an MVSNet folder it lacks: {', '.join(missing_mvsnet)}",
        path, "pass a COLMAP workspace (images/ + sparse/), an undistorted dense workspace, an MVSNet "
              "folder (cams/, pair.txt, images/), or run `mvsrecon sfm` on the photos first")


def _files_digest(files: list[Path], root: Path) -> str:
    h = hashlib.sha256()
    for p in files:
        h.update(str(p.relative_to(root)).encode() + b"\0")
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _model_fingerprint(model_dir: Path) -> str:
    return _files_digest(sorted(p for p in model_dir.iterdir() if p.is_file() and p.suffix in (".bin", ".txt")),
                         model_dir)


def workspace_fingerprint(ws: Workspace) -> str:
    """sha256 (16 hex digits) of what defines a workspace's cameras: its COLMAP model files, or
    an MVSNet folder's cam files and pair.txt. Changes when the reconstruction is redone."""
    if ws.model_dir is not None:
        return _model_fingerprint(ws.model_dir)
    files = sorted((ws.root / "cams").glob("*_cam.txt")) + [ws.root / "pair.txt"]
    return _files_digest(files, ws.root)


def undistorted_workspace(ws: Workspace, target: Path, *, num_threads: int = -1) -> Path:
    """Undistort ``ws``'s model and images into the dense workspace ``target`` (reused when done)."""
    from ..sfm.colmap import undistort_job  # noqa: PLC0415
    from ..stage import check_stage, write_marker  # noqa: PLC0415
    from ..utils.isolated import run_isolated  # noqa: PLC0415

    conf = {"model": _model_fingerprint(ws.model_dir), "images": str(ws.image_dir.resolve())}
    state = check_stage(target, UNDISTORT_STAGE, conf, overwrite=True)
    if state.done and _model_format(target / "sparse"):
        return target
    tmp = target.parent / f".{target.name}.tmp"
    try:
        shutil.rmtree(tmp, ignore_errors=True)
        if target.exists():
            shutil.rmtree(target)
        tmp.parent.mkdir(parents=True, exist_ok=True)
        run_isolated(undistort_job, ws.model_dir, ws.image_dir, tmp, num_threads=num_threads, label="pycolmap",
                     error=SfMError, stderr_file=tmp.parent / f"{tmp.name}.stderr")
        tmp.rename(target)
        (tmp.parent / f"{tmp.name}.stderr").unlink(missing_ok=True)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise WorkspaceError(f"cannot write the undistorted images ({e.strerror or e})", target,
                             "pass a writable undistort folder (--undistort-dir) or copy the workspace "
                             "somewhere writable") from e
    write_marker(target, UNDISTORT_STAGE, conf, inputs={"model": ws.model_dir, "images": ws.image_dir})
    return target


def _check_orientation(image_dir: Path, names: list[str]) -> None:
    """COLMAP models describe the stored pixels; our reader applies EXIF rotations: refuse a mix."""
    from ..io.images import exif_orientation  # noqa: PLC0415

    rotated = [n for n in names if (image_dir / n).is_file() and exif_orientation(image_dir / n) != 1]
    if rotated:
        raise WorkspaceError(
            f"{len(rotated)} image(s) carry an EXIF rotation, which COLMAP ignores but mvsrecon applies, "
            f"so poses and pixels would disagree: {', '.join(rotated[:8])}", image_dir,
            "run `mvsrecon sfm` on the original photos (it writes them upright first), or strip the "
            "orientation tag (e.g. exiftool -Orientation=1 -n) and rerun COLMAP")


def import_workspace(path: str | Path, *, undistort_dir: str | Path | None = None,
                     num_threads: int = -1) -> Scene:
    """Read a workspace (module docstring) as a Scene of undistorted pinhole views.

    COLMAP models with distorted cameras are undistorted into ``undistort_dir`` (default:
    ``undistorted/`` beside ``images/``) first. The Scene's ``root`` is the workspace folder;
    COLMAP scenes carry the sparse points (for :func:`mvsrecon.scene.prepare.prepare_scene`),
    MVSNet scenes their depth ranges and source views.
    """
    from ..io.colmap_model import read_colmap_model  # noqa: PLC0415
    from .colmap import scene_from_reconstruction  # noqa: PLC0415
    from .mvsnet import load_mvsnet_scene  # noqa: PLC0415
    from ..sfm.colmap import needs_undistortion  # noqa: PLC0415

    ws = find_workspace(path)
    if ws.kind == "mvsnet":
        return load_mvsnet_scene(ws.root)
    rec = read_colmap_model(ws.model_dir)
    image_dir = ws.image_dir
    if needs_undistortion(rec):
        target = Path(undistort_dir) if undistort_dir is not None else ws.root / "undistorted"
        undistorted_workspace(ws, target, num_threads=num_threads)
        rec = read_colmap_model(target / "sparse")
        image_dir = target / "images"
    _check_orientation(image_dir, [im.name for im in rec.images.values() if im.has_pose])
    scene = scene_from_reconstruction(rec, image_dir)
    scene.root = ws.root
    return scene
