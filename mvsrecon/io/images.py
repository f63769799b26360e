"""Reading, writing and listing photos.

Every image comes out as (H,W,3) uint8 RGB with its EXIF orientation applied, whatever it was
on disk (grayscale, palette, RGBA, 16-bit): the pixel grid our cameras refer to is the one a
person sees. Decoding uses Pillow, which (unlike OpenCV) reports truncated files instead of
returning a half-grey image.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ImageReadError, InputError
from .atomic import atomic_path

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")
"""Suffixes we treat as images (compared case-insensitively)."""

_EXIF_ORIENTATION = 0x0112
_SWAPS_AXES = {5, 6, 7, 8}  # EXIF orientations that rotate by 90 degrees
_WRITE_FORMATS = {".png": "PNG", ".jpg": "JPEG", ".jpeg": "JPEG"}


def _pil():
    from PIL import Image, ImageOps  # noqa: PLC0415 (keeps `import mvsrecon.io` light)

    return Image, ImageOps


def is_image_file(path: str | Path) -> bool:
    """True when ``path`` has one of :data:`IMAGE_EXTENSIONS` and is not a hidden file."""
    path = Path(path)
    return path.suffix.lower() in IMAGE_EXTENSIONS and not path.name.startswith(".")


def _to_rgb8(img) -> np.ndarray:
    """A decoded PIL image of any mode -> (H,W,3) uint8 RGB."""
    mode = img.mode
    if mode.startswith("I;16") or mode == "I":
        values = np.asarray(img, dtype=np.int64)  # H,W (16-bit range)
        gray = (np.clip(values, 0, 65535) >> 8).astype(np.uint8)
    elif mode == "F":
        values = np.asarray(img, dtype=np.float64)  # H,W
        if np.nanmax(values, initial=0.0) <= 1.0:
            values = values * 255.0
        gray = np.clip(np.nan_to_num(values), 0, 255).round().astype(np.uint8)
    else:
        if mode != "RGB":
            img = img.convert("RGB")  # L, P, RGBA, LA, CMYK, 1; 16-bit RGB already keeps the high byte
        return np.ascontiguousarray(np.asarray(img, dtype=np.uint8))
    return np.repeat(gray[..., None], 3, axis=2)  # H,W,3


def read_image(path: str | Path) -> np.ndarray:
    """Decode an image file to (H,W,3) uint8 RGB, EXIF orientation applied.

    Raises InputError when the file is missing and ImageReadError when it cannot be decoded
    (not an image, corrupt or truncated).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("image file not found", path, "check the image folder and the file name")
    Image, ImageOps = _pil()
    try:
        with Image.open(path) as img:
            img.load()
            img = ImageOps.exif_transpose(img)
            return _to_rgb8(img)
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
        raise ImageReadError(f"cannot decode image ({e})", path,
                             "the file is corrupt, truncated or not an image: replace it or remove it "
                             "from the image folder") from e


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image after EXIF orientation, read from the header only."""
    path = Path(path)
    if not path.is_file():
        raise InputError("image file not found", path, "check the image folder and the file name")
    Image, _ = _pil()
    try:
        with Image.open(path) as img:
            width, height = img.size
            orientation = img.getexif().get(_EXIF_ORIENTATION, 1)
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
        raise ImageReadError(f"cannot read image header ({e})", path,
                             "the file is corrupt or not an image: replace it or remove it") from e
    if orientation in _SWAPS_AXES:
        width, height = height, width
    return width, height


def exif_orientation(path: str | Path) -> int:
    """The EXIF orientation tag of an image (1 = as stored, also when there is no EXIF)."""
    Image, _ = _pil()
    try:
        with Image.open(path) as img:
            return int(img.getexif().get(_EXIF_ORIENTATION, 1))
    except (OSError, ValueError, SyntaxError) as e:
        raise ImageReadError(f"cannot read image header ({e})", path) from e


def write_image(path: str | Path, rgb: np.ndarray, *, jpeg_quality: int = 95) -> Path:
    """Write (H,W,3) uint8 RGB (or (H,W) uint8 gray) atomically; PNG or JPEG by the suffix."""
    path = Path(path)
    fmt = _WRITE_FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise InputError(f"cannot write images with suffix {path.suffix!r}", path,
                         "use a .png, .jpg or .jpeg file name")
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or not (rgb.ndim == 2 or (rgb.ndim == 3 and rgb.shape[2] == 3)):
        raise ValueError(f"write_image expects (H,W,3) or (H,W) uint8, got {rgb.dtype} {rgb.shape}")
    Image, _ = _pil()
    img = Image.fromarray(np.ascontiguousarray(rgb))
    options = {"quality": jpeg_quality} if fmt == "JPEG" else {}
    with atomic_path(path) as tmp:
        img.save(tmp, format=fmt, **options)
    return path


def list_images(folder: str | Path) -> tuple[list[Path], list[Path]]:
    """The images directly inside ``folder``, sorted by file name, and the files skipped.

    Returns (images, skipped): ``skipped`` are the other files (unsupported suffixes, hidden
    files such as ``._IMG_0001.JPG``), also sorted; sub-folders are ignored. Raises InputError
    when the folder is missing or holds no image.
    """
    folder = Path(folder)
    if not folder.exists():
        raise InputError("image folder not found", folder, "pass the folder that holds your photos")
    if not folder.is_dir():
        raise InputError("expected a folder of images, got a file", folder,
                         "pass the folder that holds the photos, not a single file")
    images: list[Path] = []
    skipped: list[Path] = []
    for entry in sorted(folder.iterdir(), key=lambda p: p.name):
        if not entry.is_file():
            continue
        (images if is_image_file(entry) else skipped).append(entry)
    if not images:
        raise InputError(
            f"no images in the folder ({len(skipped)} other files)", folder,
            f"put the photos directly in this folder; supported: {', '.join(IMAGE_EXTENSIONS)} "
            "(any letter case)")
    return images, skipped
