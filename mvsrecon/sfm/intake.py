"""Photo intake: the usable photos of a folder, checked before COLMAP sees them.

Other files are skipped with a note, undecodable or truncated images are named and skipped,
byte-identical duplicates are dropped, and photos with an EXIF rotation are written upright
(COLMAP ignores EXIF orientation, our image reader applies it; upright copies make both see
the same pixels).
"""
from __future__ import annotations

import hashlib
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ..errors import ImageReadError, InputError
from ..io.atomic import atomic_path
from ..io.images import IMAGE_EXTENSIONS, exif_orientation, image_size, list_images

NOT_AN_IMAGE = "not an image file"
MIN_PHOTO_SIDE = 64
"""Photos whose longer side is below this are refused: SfM never registered such synthetic scenes
(8 views of 32x24 .. 80x60 px, two seeds each: none; 96x72: one of two; 128x96 and up: both)."""
SMALL_PHOTO_SIDE = 128
"""Below this longer side a failed SfM says the photos are small, not that they must overlap."""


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
    alpha: list[str] = field(default_factory=list)
    """Images with an alpha channel (transparency), which every stage ignores."""


def name_list(names: list[str], limit: int = 12) -> str:
    """``names`` joined by commas, at most ``limit`` of them and a count of the rest."""
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def images_fingerprint(folder: str | Path) -> str:
    """A cheap identity of an image folder: sha256 of its image names and byte sizes.

    Changes when photos are added, removed, renamed or replaced by files of another size.
    """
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


def has_alpha(path: Path) -> bool:
    """Whether the image has an alpha channel or a transparent colour (read from its header)."""
    from PIL import Image  # noqa: PLC0415

    with Image.open(path) as img:
        return "A" in img.getbands() or "transparency" in img.info


def _file_digest(path: Path) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _write_upright(src: Path, dst: Path) -> None:
    """Write ``src`` with its EXIF orientation applied and the orientation tag removed."""
    from PIL import Image, ImageOps  # noqa: PLC0415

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
    folder = Path(folder)
    images, others = list_images(folder)
    skipped = [(p.name, NOT_AN_IMAGE) for p in others]
    names: list[str] = []
    duplicates: list[tuple[str, str]] = []
    sizes: dict[str, tuple[int, int]] = {}
    rotated: list[str] = []
    alpha: list[str] = []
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
                if has_alpha(p):
                    alpha.append(p.name)
        if on_image is not None:
            on_image(p.name)

    if len(names) < 2:
        detail = "; ".join(f"{n}: {r}" for n, r in skipped + [(d, f"duplicate of {o}") for d, o in duplicates])
        found = "no usable image" if not names else f"only one usable image ({names[0]})"
        raise InputError(f"structure from motion needs at least 2 overlapping photos, found {found}"
                         + (f" (left out: {detail})" if detail else ""), folder,
                         "add more photos of the scene, taken from different positions")

    largest = max(sizes.values(), key=max)
    if max(largest) < MIN_PHOTO_SIDE:
        raise InputError(f"the photos are too small for structure from motion (the largest is "
                         f"{largest[0]}x{largest[1]} px): SIFT finds too few features in them", folder,
                         f"use photos of at least {SMALL_PHOTO_SIDE} px on the longer side (full-size photos work best)")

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
                    duplicates=duplicates, rotated=rotated, sizes=sizes, alpha=alpha)


def intake_warnings(image_set: ImageSet, work_dir: Path) -> list[str]:
    """One line per kind of file left out (other files grouped, unreadable photos, duplicates,
    sub-folders) and one for photos written upright into ``work_dir``."""
    warnings = []
    others = [n for n, r in image_set.skipped if r == NOT_AN_IMAGE]
    if others:
        warnings.append(f"skipped {len(others)} file(s) that are not photos mvsrecon reads: "
                        f"{name_list(others, 6)} (supported: {', '.join(IMAGE_EXTENSIONS)})")
    warnings += [f"skipped {n}: {r}" for n, r in image_set.skipped if r != NOT_AN_IMAGE]
    warnings += [f"skipped {n}: identical to {o}" for n, o in image_set.duplicates]
    folders = sorted(p.name for p in image_set.source.iterdir() if p.is_dir() and not p.name.startswith("."))
    if folders:
        warnings.append(f"sub-folders are not searched for photos: {name_list(folders, 6)}")
    if image_set.alpha:
        warnings.append(f"{len(image_set.alpha)} photo(s) have an alpha channel, which is ignored (transparent "
                        f"pixels count with the colour stored under them): {name_list(image_set.alpha, 6)}")
    if image_set.rotated:
        warnings.append(f"{len(image_set.rotated)} photo(s) with an EXIF rotation were written upright "
                        f"into {work_dir / 'images_upright'} (COLMAP ignores EXIF orientation)")
    return warnings
