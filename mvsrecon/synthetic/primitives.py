"""Analytic surface primitives: exact ray intersection and fine tessellation.

Every primitive answers two questions:

* :meth:`intersect` — where does a bundle of rays from one origin first hit it? Exact
  (closed form), float64, so ground-truth depth and normals carry no mesh error.
* :meth:`tessellate` — a triangle mesh of its *visible* surface (faces that rest on the
  ground are left out), fine enough that the mesh is within ``tol`` of the true surface.

Rays are ``origin + t * dirs``. With camera rays built as ``R^T K^-1 [x y 1]^T`` the
parameter ``t`` is the z-depth of the hit. ``t = inf`` means no hit.

Oriented primitives (box, cylinder) keep a local frame: ``x_world = rot @ x_local + center``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

EPS_T = 1e-9
"""Hits closer than this along the ray (in units of ``t``) are ignored."""


def _as_rot(rot) -> np.ndarray:
    return np.eye(3) if rot is None else np.asarray(rot, dtype=np.float64).reshape(3, 3)


def rowmul(a: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``a @ m`` for a (N,3) and m (3,k), written out per column: numpy's matmul with an inner
    size of 3 is many times slower than three fused multiply-adds."""
    m = np.asarray(m, dtype=a.dtype)
    if m.ndim == 1:
        return a[:, 0] * m[0] + a[:, 1] * m[1] + a[:, 2] * m[2]
    out = np.empty((len(a), m.shape[1]), a.dtype)
    for c in range(m.shape[1]):
        out[:, c] = a[:, 0] * m[0, c] + a[:, 1] * m[1, c] + a[:, 2] * m[2, c]
    return out


def _safe_inv(d: np.ndarray) -> np.ndarray:
    """1/d with exact zeros nudged to a tiny signed value (slab tests stay NaN-free)."""
    d = np.where(np.abs(d) < 1e-300, 1e-300, d)
    return 1.0 / d


@dataclass
class Primitive:
    """Common fields: ``material`` (index into the scene's material table), ``name`` and
    ``surface``: primitives with the same non-empty ``surface`` are pieces of one surface and
    share one texture domain (no seam in the pattern where they meet)."""

    material: int = 0
    name: str = ""
    surface: str = ""

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """origin (3,), dirs (N,3) -> t (N,) (inf: miss), outward unit normals (N,3) (world)."""
        raise NotImplementedError

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned bounding box (min (3,), max (3,))."""
        raise NotImplementedError

    def tessellate(self, tol: float) -> tuple[np.ndarray, np.ndarray]:
        """Triangle mesh within ``tol`` of the surface: vertices (V,3) float64, faces (F,3) int64
        (counter-clockwise seen from outside)."""
        raise NotImplementedError


@dataclass
class Quad(Primitive):
    """A planar rectangle: ``center`` (3,), unit in-plane axes ``u``, ``v`` (3,), half sizes
    ``half`` (2,). Its normal ``u x v`` is the side it is seen from."""

    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    u: np.ndarray = field(default_factory=lambda: np.array([1.0, 0, 0]))
    v: np.ndarray = field(default_factory=lambda: np.array([0, 1.0, 0]))
    half: np.ndarray = field(default_factory=lambda: np.ones(2))

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, float)
        self.u = np.asarray(self.u, float) / np.linalg.norm(self.u)
        self.v = np.asarray(self.v, float) / np.linalg.norm(self.v)
        self.half = np.asarray(self.half, float)

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.u, self.v)

    def intersect(self, origin, dirs):
        n = self.normal
        denom = rowmul(dirs, n)  # N
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((self.center - origin) @ n) / denom  # N
        ok = np.isfinite(t) & (t > EPS_T)
        p = origin + np.where(ok, t, 0.0)[:, None] * dirs - self.center  # N,3
        ok &= (np.abs(rowmul(p, self.u)) <= self.half[0]) & (np.abs(rowmul(p, self.v)) <= self.half[1])
        t = np.where(ok, t, np.inf)
        return t, np.broadcast_to(n, dirs.shape).copy()

    def corners(self) -> np.ndarray:
        """(4,3) corners, counter-clockwise seen from the normal side."""
        a, b = self.half[0] * self.u, self.half[1] * self.v
        c = self.center
        return np.stack([c - a - b, c + a - b, c + a + b, c - a + b])

    def aabb(self):
        c = self.corners()
        return c.min(0), c.max(0)

    def tessellate(self, tol):
        return self.corners(), np.array([[0, 1, 2], [0, 2, 3]])


@dataclass
class Box(Primitive):
    """An oriented box: ``center`` (3,), ``half`` sizes (3,) along the local axes, ``rot`` (3,3)
    local-to-world. ``hide_bottom`` leaves the local -z face out of the mesh (it rests on
    something and is never seen)."""

    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    half: np.ndarray = field(default_factory=lambda: np.ones(3))
    rot: np.ndarray | None = None
    hide_bottom: bool = False

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, float)
        self.half = np.asarray(self.half, float)
        self.rot = _as_rot(self.rot)

    def intersect(self, origin, dirs):
        o = self.rot.T @ (origin - self.center)  # 3
        d = rowmul(dirs, self.rot)  # N,3  (= R^T d per row)
        inv = _safe_inv(d)  # N,3
        t1 = (-self.half - o) * inv  # N,3
        t2 = (self.half - o) * inv  # N,3
        tnear = np.minimum(t1, t2)  # N,3
        tfar = np.maximum(t1, t2)  # N,3
        axis = np.argmax(tnear, axis=1)  # N
        t0 = tnear[np.arange(len(d)), axis]  # N
        t_exit = tfar.min(axis=1)  # N
        ok = (t0 <= t_exit) & (t0 > EPS_T)
        n_local = np.zeros_like(d)  # N,3
        n_local[np.arange(len(d)), axis] = -np.sign(d[np.arange(len(d)), axis])
        return np.where(ok, t0, np.inf), rowmul(n_local, self.rot.T)

    def corners(self) -> np.ndarray:
        """(8,3) world corners; index bits (x, y, z) = (i & 1, i >> 1 & 1, i >> 2 & 1)."""
        s = np.array([[(i >> k) & 1 for k in range(3)] for i in range(8)], float) * 2 - 1  # 8,3
        return (s * self.half) @ self.rot.T + self.center

    def aabb(self):
        c = self.corners()
        return c.min(0), c.max(0)

    def tessellate(self, tol):
        # faces as corner-index quads, counter-clockwise seen from outside
        quads = [(0, 4, 6, 2), (1, 3, 7, 5),  # -x, +x
                 (0, 1, 5, 4), (2, 6, 7, 3),  # -y, +y
                 (0, 2, 3, 1), (4, 5, 7, 6)]  # -z, +z
        if self.hide_bottom:
            quads.pop(4)
        faces = [f for a, b, c, d in quads for f in ((a, b, c), (a, c, d))]
        return self.corners(), np.array(faces, dtype=np.int64)


@dataclass
class Sphere(Primitive):
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radius: float = 1.0

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, float)

    def intersect(self, origin, dirs):
        oc = origin - self.center  # 3
        a = np.einsum("ij,ij->i", dirs, dirs)  # N
        b = rowmul(dirs, oc)  # N
        c = oc @ oc - self.radius ** 2
        disc = b * b - a * c  # N
        ok = disc >= 0
        t = (-b - np.sqrt(np.where(ok, disc, 0.0))) / a  # N
        ok &= t > EPS_T
        t = np.where(ok, t, np.inf)
        p = origin + np.where(ok, t, 0.0)[:, None] * dirs  # N,3
        return t, (p - self.center) / self.radius

    def aabb(self):
        return self.center - self.radius, self.center + self.radius

    def tessellate(self, tol):
        # UV sphere with vertices pushed out so that the mesh straddles the sphere: the
        # largest deviation is about half the chord sagitta of a cell's diagonal.
        r = self.radius
        step = 2 * np.arccos(max(1 - 2 * tol / r, -1.0)) / np.sqrt(2)
        n_lat = max(8, int(np.ceil(np.pi / step)))
        n_lon = 2 * n_lat
        theta = np.linspace(0, np.pi, n_lat + 1)[1:-1]  # L inner latitudes
        phi = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)  # M
        st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
        ring = np.stack([st * np.cos(phi), st * np.sin(phi), np.repeat(ct, n_lon, 1)], -1)  # L,M,3
        unit = np.concatenate([[[0, 0, 1.0]], ring.reshape(-1, 3), [[0, 0, -1.0]]])  # V,3
        sag = 1 - np.cos(np.sqrt(2) * np.pi / n_lat / 2)
        verts = self.center + unit * r * (1 + sag / 2)
        n_in, last = len(theta), len(unit) - 1
        j = np.arange(n_lon)
        jn = (j + 1) % n_lon
        top = np.stack([np.zeros(n_lon, int), 1 + j, 1 + jn], 1)
        bot = np.stack([np.full(n_lon, last), 1 + (n_in - 1) * n_lon + jn, 1 + (n_in - 1) * n_lon + j], 1)
        i = np.arange(n_in - 1)[:, None]
        a, b = 1 + i * n_lon + j, 1 + (i + 1) * n_lon + j  # L-1,M
        c, d = 1 + (i + 1) * n_lon + jn, 1 + i * n_lon + jn
        band = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
        return verts, np.concatenate([top, band, bot]).astype(np.int64)


@dataclass
class Cylinder(Primitive):
    """A capped cylinder along its local z axis: ``center`` (3,), ``radius``, ``half_height``,
    ``rot`` (3,3) local-to-world. ``hide_bottom`` / ``hide_top`` leave the local -z / +z cap
    out of the mesh (it rests on, or carries, something that covers it)."""

    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radius: float = 1.0
    half_height: float = 1.0
    rot: np.ndarray | None = None
    hide_bottom: bool = False
    hide_top: bool = False

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, float)
        self.rot = _as_rot(self.rot)

    def intersect(self, origin, dirs):
        o = self.rot.T @ (origin - self.center)  # 3
        d = rowmul(dirs, self.rot)  # N,3
        r, h = self.radius, self.half_height
        # side: (ox + t dx)^2 + (oy + t dy)^2 = r^2
        a = d[:, 0] ** 2 + d[:, 1] ** 2  # N
        b = d[:, 0] * o[0] + d[:, 1] * o[1]  # N
        c = o[0] ** 2 + o[1] ** 2 - r * r
        disc = b * b - a * c  # N
        with np.errstate(divide="ignore", invalid="ignore"):
            ts = (-b - np.sqrt(np.where(disc >= 0, disc, 0.0))) / a  # N
        zs = o[2] + ts * d[:, 2]
        side_ok = (disc >= 0) & (a > 0) & (ts > EPS_T) & (np.abs(zs) <= h)
        ts = np.where(side_ok, ts, np.inf)
        # caps: the one facing the ray origin
        cap_z = np.where(o[2] >= 0, h, -h)
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = (cap_z - o[2]) / d[:, 2]  # N
            xc = o[0] + tc * d[:, 0]
            yc = o[1] + tc * d[:, 1]
        cap_ok = np.isfinite(tc) & (tc > EPS_T) & (xc * xc + yc * yc <= r * r) & (np.abs(o[2]) > h)
        tc = np.where(cap_ok, tc, np.inf)
        use_cap = tc < ts
        t = np.minimum(ts, tc)
        hit = np.isfinite(t)
        tt = np.where(hit, t, 0.0)
        p = o + tt[:, None] * d  # N,3
        n_local = np.zeros_like(d)  # N,3
        n_local[:, 0] = np.where(use_cap, 0.0, p[:, 0] / r)
        n_local[:, 1] = np.where(use_cap, 0.0, p[:, 1] / r)
        n_local[:, 2] = np.where(use_cap, np.sign(cap_z) * 1.0, 0.0)
        return t, rowmul(n_local, self.rot.T)

    def aabb(self):
        # bound of the two cap discs
        axis = self.rot[:, 2]
        ext = self.radius * np.sqrt(np.clip(1 - axis ** 2, 0, 1)) + self.half_height * np.abs(axis)
        return self.center - ext, self.center + ext

    def tessellate(self, tol):
        r, h = self.radius, self.half_height
        n_seg = max(16, int(np.ceil(np.pi / np.arccos(max(1 - 2 * tol / r, -1.0)))))
        sag = 1 - np.cos(np.pi / n_seg)
        rr = r * (1 + sag / 2)  # straddle the true circle
        phi = np.linspace(0, 2 * np.pi, n_seg, endpoint=False)
        ring = np.stack([rr * np.cos(phi), rr * np.sin(phi)], -1)  # S,2
        bottom = np.concatenate([ring, np.full((n_seg, 1), -h)], 1)
        top = np.concatenate([ring, np.full((n_seg, 1), h)], 1)
        local = np.concatenate([bottom, top, [[0, 0, -h], [0, 0, h]]])
        cb, ct = 2 * n_seg, 2 * n_seg + 1
        faces = []
        for j in range(n_seg):
            k = (j + 1) % n_seg
            faces += [(j, k, n_seg + k), (j, n_seg + k, n_seg + j)]  # side
            if not self.hide_top:
                faces.append((ct, n_seg + j, n_seg + k))  # top cap
            if not self.hide_bottom:
                faces.append((cb, k, j))
        return local @ self.rot.T + self.center, np.array(faces, dtype=np.int64)
