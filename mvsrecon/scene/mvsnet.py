"""Our :class:`~mvsrecon.scene.model.Scene` from and to an MVSNet folder (the format: :mod:`mvsrecon.io.mvsnet`).

**names.json.** ``save_mvsnet_scene`` always writes it so that a round trip keeps the
original image names (other MVSNet readers ignore it); without it, a view's name is its
image file name.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Callable

from ..errors import FormatError, InputError, WorkspaceError
from ..io.atomic import atomic_path, write_json_atomic
from ..io.images import IMAGE_EXTENSIONS, exif_orientation, image_size, is_image_file, read_image, write_image
from ..io.mvsnet import (CAM_NAME, DEFAULT_DEPTH_NUM, MvsnetCam, read_cam_file, read_pair_file, write_cam_file,
                         write_pair_file)
from .model import Scene, View


def view_cam(view: View, depth_num: int = DEFAULT_DEPTH_NUM) -> MvsnetCam:
    """The cam file of a view with a known depth range (``depth_num`` >= 2 planes)."""
    if view.depth_range is None:
        raise WorkspaceError(f"view {view.name!r} has no depth range; MVSNet cams need one",
                             view.image_path,
                             "compute depth ranges first (scene preparation) before exporting")
    if depth_num < 2:
        raise ValueError(f"depth_num must be >= 2, got {depth_num}")
    near, far = (float(d) for d in view.depth_range)
    return MvsnetCam(T=view.T, K=view.K, depth_min=near, depth_interval=(far - near) / (depth_num - 1),
                      depth_num=int(depth_num), depth_max=far)


def _view_images(image_dir: Path) -> dict[int, Path]:
    """{view id: image path} for files named with a number, e.g. ``00000012.jpg``."""
    found: dict[int, Path] = {}
    for p in sorted(image_dir.iterdir()):
        if p.is_file() and is_image_file(p) and p.stem.isdigit():
            found.setdefault(int(p.stem), p)
    return found


def load_mvsnet_scene(folder: str | Path, *, default_depth_num: int = DEFAULT_DEPTH_NUM) -> Scene:
    """Read an MVSNet folder (``cams/``, ``images/``, optional ``pair.txt`` and ``names.json``).

    Views are ordered by view id; sources are mapped from view ids to view indices (sources
    naming views that are absent are dropped). Image sizes come from the image headers.
    """
    folder = Path(folder)
    cam_dir, image_dir = folder / "cams", folder / "images"
    if not folder.is_dir():
        raise InputError("MVSNet folder not found", folder)
    for sub in (cam_dir, image_dir):
        if not sub.is_dir():
            raise WorkspaceError(f"not an MVSNet folder: no {sub.name}/ folder", folder,
                                 "an MVSNet folder holds cams/, images/ and pair.txt")
    cams: dict[int, Path] = {}
    for p in cam_dir.iterdir():
        m = CAM_NAME.match(p.name)
        if m:
            cams[int(m.group(1))] = p
    if not cams:
        raise WorkspaceError("no cam files (NNNNNNNN_cam.txt) in cams/", cam_dir)
    images = _view_images(image_dir)
    names: dict[str, str] = {}
    names_path = folder / "names.json"
    if names_path.is_file():
        try:
            names = {str(k): str(v) for k, v in json.loads(names_path.read_text()).items()}
        except (ValueError, AttributeError) as e:
            raise FormatError(f"names.json is not a JSON object of names ({e})", names_path) from e

    ids = sorted(cams)
    views: list[View] = []
    for vid in ids:
        if vid not in images:
            raise WorkspaceError(f"view {vid} has a cam file but no image "
                                 f"(looked for images/{vid:08d}{{{','.join(IMAGE_EXTENSIONS)}}})",
                                 cam_dir / cams[vid].name, "add the image or remove the cam file")
        cam = read_cam_file(cams[vid])
        width, height = image_size(images[vid])
        views.append(View(name=names.get(f"{vid:08d}", images[vid].name), image_path=images[vid],
                          width=width, height=height, K=cam.K, T=cam.T,
                          depth_range=cam.depth_range(default_depth_num)))
    index = {vid: i for i, vid in enumerate(ids)}
    pair_path = folder / "pair.txt"
    if pair_path.is_file():
        for ref, sources in read_pair_file(pair_path):
            if ref in index:
                views[index[ref]].sources = [(index[s], score) for s, score in sources
                                             if s in index and s != ref]
    return Scene(views=views, root=folder)


def _export_image(view: View, target: Path) -> None:
    """Copy the image when its bytes already suit the target suffix, else re-encode it."""
    same_kind = {view.image_path.suffix.lower(), target.suffix.lower()} <= {".jpg", ".jpeg"} or \
        view.image_path.suffix.lower() == target.suffix.lower()
    actual = image_size(view.image_path)
    if actual != view.size:
        raise InputError(f"image of view {view.name!r} is {actual[0]}x{actual[1]}, the scene "
                         f"says {view.width}x{view.height}", view.image_path,
                         "the scene does not describe these images: rebuild it from them")
    if same_kind and exif_orientation(view.image_path) == 1:
        with atomic_path(target) as tmp:
            shutil.copyfile(view.image_path, tmp)
    else:
        write_image(target, read_image(view.image_path))


def save_mvsnet_scene(scene: Scene, folder: str | Path, *, depth_num: int = DEFAULT_DEPTH_NUM,
                      image_ext: str = ".jpg", on_view: Callable[[], None] | None = None) -> Path:
    """Write ``scene`` as an MVSNet folder: images, cams, pair.txt and names.json.

    View i becomes id i (``images/%08d<image_ext>``, ``cams/%08d_cam.txt``). Images are copied
    when already in the target format with no EXIF rotation, else decoded (EXIF applied) and
    re-encoded. Every view needs a depth range. ``on_view()`` is called after each view is
    written (for a progress bar). Returns the folder.
    """
    folder = Path(folder)
    image_ext = image_ext if image_ext.startswith(".") else "." + image_ext
    if image_ext.lower() not in (".jpg", ".jpeg", ".png"):
        raise InputError(f"cannot export images as {image_ext!r}", folder, "use .jpg or .png")
    cams = [view_cam(v, depth_num) for v in scene.views]  # fail before writing
    for i, view in enumerate(scene.views):
        _export_image(view, folder / "images" / f"{i:08d}{image_ext}")
        write_cam_file(folder / "cams" / f"{i:08d}_cam.txt", cams[i])
        if on_view is not None:
            on_view()
    write_pair_file(folder / "pair.txt", [(i, list(v.sources)) for i, v in enumerate(scene.views)])
    write_json_atomic(folder / "names.json", {f"{i:08d}": v.name for i, v in enumerate(scene.views)})
    return folder
