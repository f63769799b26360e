"""Resize and crop one view (image, depth, mask) and keep its intrinsics consistent (pure functions).

Conventions as everywhere in mvsrecon: K's top-left pixel centre is (0, 0). Resizing an
image from (H, W) to (h, w) maps pixel centres ``x -> sx (x + 0.5) - 0.5`` with ``sx = w / W``
(what ``cv2.resize`` samples), so ``fx, skew -> sx *``, ``cx -> sx (cx + 0.5) - 0.5`` and the
same for y. Cropping at (y0, x0) subtracts the offset from the principal point. (The
official loader scales cx by ``sx`` only, a shift of ``0.5 (1 - sx)`` px.)
"""
from __future__ import annotations

import cv2
import numpy as np


def resized_size(height: int, width: int, scale: float) -> tuple[int, int]:
    """(h, w) of an image resized by ``scale`` (rounded to the nearest pixel, at least 1)."""
    return max(1, int(round(height * scale))), max(1, int(round(width * scale)))


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """(3,3) K of an image resized by (sx, sy) per axis (pixel-centre convention, see the module)."""
    out = np.asarray(K, dtype=np.float64).copy()
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = sx * (out[0, 2] + 0.5) - 0.5
    out[1, 2] = sy * (out[1, 2] + 0.5) - 0.5
    return out


def crop_intrinsics(K: np.ndarray, y0: int, x0: int) -> np.ndarray:
    """(3,3) K of the crop whose top-left pixel is (y0, x0) of the image."""
    out = np.asarray(K, dtype=np.float64).copy()
    out[0, 2] -= x0
    out[1, 2] -= y0
    return out


def resize_view(image: np.ndarray, K: np.ndarray, size: tuple[int, int], depth: np.ndarray | None = None,
                mask: np.ndarray | None = None):
    """Resize image (H,W,3) to ``size`` = (h, w); depth/mask (H,W) by nearest pixel centre.

    Returns (image (h,w,3), K (3,3), depth (h,w) or None, mask (h,w) or None). Images shrink
    with area averaging and grow bilinearly.
    """
    H, W = image.shape[:2]
    h, w = size
    if (h, w) == (H, W):
        return image, np.asarray(K, dtype=np.float64), depth, mask
    interp = cv2.INTER_AREA if h < H or w < W else cv2.INTER_LINEAR
    image = cv2.resize(image, (w, h), interpolation=interp)
    if depth is not None:
        depth = resize_nearest(depth, (h, w))
    if mask is not None:
        mask = resize_nearest(mask, (h, w))
    return image, scale_intrinsics(K, w / W, h / H), depth, mask


def resize_nearest(a: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H,W,...) -> (h,w,...) by the nearest pixel centre: output pixel i takes input pixel
    floor((i + 0.5) H / h). Integer arithmetic, so the result is exact and the same whatever the
    OpenCV version (OpenCV 4 and 5 round INTER_NEAREST_EXACT's ties differently)."""
    (H, W), (h, w) = a.shape[:2], size
    ys = (2 * np.arange(h) + 1) * H // (2 * h)
    xs = (2 * np.arange(w) + 1) * W // (2 * w)
    return a[ys[:, None], xs]


def crop_view(image: np.ndarray, K: np.ndarray, y0: int, x0: int, size: tuple[int, int],
              depth: np.ndarray | None = None, mask: np.ndarray | None = None):
    """The ``size`` = (h, w) window at (y0, x0) of image/depth/mask, with its K."""
    h, w = size
    if y0 < 0 or x0 < 0 or y0 + h > image.shape[0] or x0 + w > image.shape[1]:
        raise ValueError(f"crop {size} at ({y0}, {x0}) does not fit in {image.shape[:2]}")
    sl = (slice(y0, y0 + h), slice(x0, x0 + w))
    return (image[sl], crop_intrinsics(K, y0, x0), None if depth is None else depth[sl],
            None if mask is None else mask[sl])


def resize_factor(height: int, width: int, crop: tuple[int, int], enlarge: float, min_resize: float,
                  max_resize: float) -> float:
    """The official resize rule, made to always fit: ``max(ch*e/H, cw*e/W)`` clipped to
    [min_resize, max_resize], then raised to at least what makes the crop fit."""
    ch, cw = crop
    scale = max(float(np.clip(ch * enlarge / height, min_resize, max_resize)),
                float(np.clip(cw * enlarge / width, min_resize, max_resize)))
    need = max(ch / height, cw / width)
    if scale < need:
        scale = need
    # rounding must not leave the resized image a pixel short of the crop
    while True:
        h, w = resized_size(height, width, scale)
        if h >= ch and w >= cw:
            return scale
        scale *= 1.0 + 1e-4
