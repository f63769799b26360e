"""Photometric augmentation of training images (the official ColorJitter + RandomGamma).

One set of factors per sample, shared by all its views: brightness, contrast, saturation
and hue applied in a random order (torchvision's definitions: brightness scales; contrast
blends with the mean grey level; saturation blends with the grey image; hue rotates the HSV
hue), each result clipped to [0, 1], then ``x ** gamma``. The official code applies the
jitter to 8-bit PIL images (rounding after every operation); we stay in float32.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .config import AugmentConfig

_GREY = np.array([0.299, 0.587, 0.114], dtype=np.float32)


@dataclass(frozen=True)
class Jitter:
    """The factors of one sample."""

    order: tuple[int, ...]
    """Operation order: 0 brightness, 1 contrast, 2 saturation, 3 hue."""
    brightness: float
    contrast: float
    saturation: float
    hue: float
    gamma: float


def draw_jitter(conf: AugmentConfig, rng: np.random.Generator) -> Jitter:
    """Random factors within the configured ranges."""
    b, c, s, h = conf.brightness, conf.contrast, conf.saturation, conf.hue
    return Jitter(order=tuple(int(i) for i in rng.permutation(4)),
                  brightness=float(rng.uniform(max(0.0, 1 - b), 1 + b)),
                  contrast=float(rng.uniform(max(0.0, 1 - c), 1 + c)),
                  saturation=float(rng.uniform(max(0.0, 1 - s), 1 + s)),
                  hue=float(rng.uniform(-h, h)),
                  gamma=float(rng.uniform(*conf.gamma)))


def _grey(img: np.ndarray) -> np.ndarray:
    return img @ _GREY  # H,W


def adjust_brightness(img: np.ndarray, f: float) -> np.ndarray:
    """(H,W,3) float in [0,1] -> ``clip(f x)``."""
    return np.clip(img * f, 0.0, 1.0)


def adjust_contrast(img: np.ndarray, f: float) -> np.ndarray:
    """Blend with the image's mean grey level: ``clip(f x + (1 - f) mean(grey))``."""
    return np.clip(img * f + (1.0 - f) * float(_grey(img).mean()), 0.0, 1.0)


def adjust_saturation(img: np.ndarray, f: float) -> np.ndarray:
    """Blend with the grey image: ``clip(f x + (1 - f) grey)``."""
    return np.clip(img * f + (1.0 - f) * _grey(img)[..., None], 0.0, 1.0)


def adjust_hue(img: np.ndarray, shift: float) -> np.ndarray:
    """Rotate the HSV hue by ``shift`` turns (in [-0.5, 0.5])."""
    if shift == 0.0:
        return img
    hsv = cv2.cvtColor(img.astype(np.float32), cv2.COLOR_RGB2HSV)  # H in degrees
    hsv[..., 0] = np.mod(hsv[..., 0] + 360.0 * shift, 360.0)
    return np.clip(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), 0.0, 1.0)


_OPS = (lambda x, j: adjust_brightness(x, j.brightness), lambda x, j: adjust_contrast(x, j.contrast),
        lambda x, j: adjust_saturation(x, j.saturation), lambda x, j: adjust_hue(x, j.hue))


def apply_jitter(image: np.ndarray, jitter: Jitter) -> np.ndarray:
    """(H,W,3) uint8 RGB -> (H,W,3) float32 in [0,1], jittered then gamma-corrected."""
    x = image.astype(np.float32) / 255.0
    for i in jitter.order:
        x = _OPS[i](x, jitter)
    return np.clip(np.power(x, jitter.gamma), 0.0, 1.0).astype(np.float32)
