"""Solid (3D) procedural textures: the colour is a function of the world point only.

Because the albedo depends on the 3D surface point and not on the view, every view sees
the same colour on the same point (up to the anti-aliasing below and the fixed,
view-independent Lambertian shading): photo-consistency holds exactly where it should.

The pattern of a material:

* multi-octave value noise (C1: trilinear on a smoothstep-warped lattice), octave
  wavelengths ``wavelength / 2**k``; this is the fine detail NCC and SIFT lock on;
* large soft colour patches (a low-frequency noise thresholded into blobs);
* small dots (a mid-frequency noise thresholded), blob-like keypoints.

Anti-aliasing: each octave is faded to its mean as its wavelength drops from 3 to 1.5
pixel footprints at the point (what a pixel's area integral does to it), and the renderer
supersamples on top. ``footprint`` is the world size of one pixel at the surface point.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

LATTICE = 64
"""Side of the periodic random lattice (1 MB: cache-resident). One octave repeats every LATTICE
wavelengths; octaves are rotated against each other, so their sum does not repeat in a scene."""


@dataclass
class Material:
    """One texture family. Colours are linear RGB in [0,1]."""

    dark: tuple[float, float, float]
    light: tuple[float, float, float]
    patch: tuple[float, float, float]
    wavelength: float
    """Wavelength (world units) of the coarsest detail octave."""
    octaves: int = 8
    gain: float = 1.5
    """Contrast of the detail: the octave sum, normalised to the noise of one octave, is scaled by this."""
    persistence: float = 0.95
    """Amplitude ratio between successive octaves (closer to 1: more fine detail)."""
    patch_wavelength: float = 0.8
    patch_amount: float = 0.7
    dot_wavelength: float = 0.09
    dot_amount: float = 0.5


def fade(wavelength: float, footprint: np.ndarray) -> np.ndarray:
    """Weight (N,) of a pattern of ``wavelength`` seen with pixel ``footprint`` (N,):
    1 above 3 footprints, 0 below 1.5, smoothstep between."""
    x = np.clip((np.float32(wavelength) / footprint - 1.5) / 1.5, 0.0, 1.0)
    return x * x * (3 - 2 * x)


class SolidTexture:
    """The textures of one scene: a random lattice, per-primitive domain offsets and
    rotations, and the material table. Deterministic in ``seed``."""

    def __init__(self, materials: list[Material], n_primitives: int, prim_material: np.ndarray, seed: int,
                 domain: np.ndarray | None = None):
        """``domain`` (P,) int: primitive k samples the noise domain of primitive ``domain[k]``, so
        pieces of one surface (a wall built around openings) read as one surface; by default
        each primitive has its own."""
        rng = np.random.default_rng([seed, 7])
        self.lattice = rng.random((LATTICE,) * 3, dtype=np.float32)
        self.materials = materials
        self.prim_material = np.asarray(prim_material, dtype=np.int64)
        # each primitive samples its own part of the noise domain, rotated
        self.offset = rng.uniform(0, LATTICE, (n_primitives, 3))
        if domain is not None:
            self.offset = self.offset[np.asarray(domain, dtype=np.int64)]
        q = rng.normal(size=(8, 4))
        self.octave_rot = np.stack([_quat_to_rot(v / np.linalg.norm(v)) for v in q])  # 8,3,3

    def _noise(self, p: np.ndarray, scale: float, prim: np.ndarray, shift: float, octave: int) -> np.ndarray:
        """Value noise at lattice coordinates ``rot_octave @ (p / scale + shift * offset[prim])``
        for points p (N,3) float32 on primitives prim (N,) -> (N,) float32 in [0,1]."""
        rot = self.octave_rot[octave % len(self.octave_rot)]
        m = (rot / scale).astype(np.float32)  # rows: lattice axes
        sh = (self.offset * shift) @ rot.T  # P,3 (per primitive, cheap)
        q = np.empty((3, len(p)), np.float32)
        for c in range(3):  # q_c = m_c . p + sh_c (explicit: a (N,3)@(3,3) matmul is slow in numpy)
            q[c] = p[:, 0] * m[c, 0] + p[:, 1] * m[c, 1] + p[:, 2] * m[c, 2] + sh[prim, c].astype(np.float32)
        f = np.floor(q)
        q -= f
        q = f + q * q * (3 - 2 * q)
        return ndimage.map_coordinates(self.lattice, q, order=1, mode="grid-wrap", prefilter=False)

    def albedo(self, points: np.ndarray, prim: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Albedo of surface points: points (N,3) world, prim (N,) primitive index, footprint (N,)
        world size of a pixel there -> (N,3) float32 RGB in [0,1]."""
        out = np.zeros((len(points), 3), np.float32)
        mat_of = self.prim_material[prim]  # N
        for m, mat in enumerate(self.materials):
            sel = np.nonzero(mat_of == m)[0]
            if len(sel):
                out[sel] = self._material(mat, points[sel], prim[sel], footprint[sel])
        return out

    def _material(self, mat: Material, p: np.ndarray, prim: np.ndarray, fp: np.ndarray) -> np.ndarray:
        p = p.astype(np.float32)
        total = np.zeros(len(p), np.float32)
        power = 0.0
        amp = 1.0
        for k in range(mat.octaves):
            lam = mat.wavelength / 2 ** k
            w = fade(lam, fp)  # N
            power += amp * amp
            if w.max() > 0:  # a faded octave contributes its mean (0.5), i.e. nothing here
                total += amp * w * (self._noise(p, lam, prim, k + 1.0, k) - 0.5)
            amp *= mat.persistence
        detail = np.clip(0.5 + total * (mat.gain / np.sqrt(power)), 0.0, 1.0)[:, None]  # N,1
        dark, light, patch = (np.asarray(c, np.float32) for c in (mat.dark, mat.light, mat.patch))
        rgb = dark + (light - dark) * detail  # N,3
        blob = self._noise(p, mat.patch_wavelength, prim, -1.0, 5)
        blob = _smoothstep(0.52, 0.62, blob)[:, None] * np.float32(mat.patch_amount)  # N,1
        rgb = rgb + (patch * (0.55 + 0.45 * detail) - rgb) * blob
        dots = self._noise(p, mat.dot_wavelength, prim, 0.5, 6)
        dots = (_smoothstep(0.66, 0.76, dots) * fade(mat.dot_wavelength, fp) * np.float32(mat.dot_amount))[:, None]
        rgb = rgb + ((1.0 - dark) * 0.9 - rgb) * dots
        return rgb.astype(np.float32)


def _smoothstep(a: float, b: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - a) / (b - a), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _quat_to_rot(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def random_material(rng: np.random.Generator, wavelength: float) -> Material:
    """A material with random, well-separated colours (a dark and a light tone of one hue, a
    patch colour of another hue)."""
    h = rng.uniform(0, 1)
    h2 = (h + rng.uniform(0.25, 0.75)) % 1.0
    s = rng.uniform(0.35, 0.8)
    dark = _hsv(h, s, rng.uniform(0.12, 0.3))
    light = _hsv((h + rng.uniform(-0.06, 0.06)) % 1, s * rng.uniform(0.4, 0.9), rng.uniform(0.75, 0.95))
    patch = _hsv(h2, rng.uniform(0.5, 0.9), rng.uniform(0.55, 0.9))
    return Material(dark, light, patch, wavelength=wavelength * rng.uniform(0.8, 1.25),
                    patch_wavelength=wavelength * rng.uniform(1.2, 2.0),
                    dot_wavelength=wavelength * rng.uniform(0.14, 0.22),
                    patch_amount=rng.uniform(0.4, 0.8), dot_amount=rng.uniform(0.3, 0.6))


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    i = int(h * 6) % 6
    f = h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]
