"""Procedural scene descriptions: primitives, materials, light and cameras, from a seed.

World frame: z up, metres-ish units. Five kinds:

* ``"objects"`` — boxes, spheres and cylinders (upright and lying) on a ground square,
  inside a low walled courtyard; cameras on an arc around them, looking down at them.
* ``"room"`` — a furnished box room (floor, ceiling, walls, table, cabinets, stools,
  balls); cameras inside, on an arc around the room centre, looking inwards.
* ``"facade"`` — a street façade with relief (plinth, pilasters, bands, sills, lintels,
  window panes, balconies, a cornice, columns) over a street; cameras on a line along the
  street looking at it.
* ``"street"`` — a long street of buildings (each its own width, height, setback, wall
  texture, window grid), the cameras walking along it 1 m apart and looking sideways at the
  façades; the street grows with ``views``, so each photo overlaps only its neighbours (about
  ±8 photos): the scene for SfM at scale (retrieval matching, drift of a long walk).
* ``"relief"`` — a façade of deep relief, the cameras walking along it as in ``"facade"``:
  windows and a door recessed 0.25-0.5 m into a wall built around the openings (reveals, glass
  and frames at the back), sills, pilasters, balconies with railings, canopies and a deep
  cornice: depth discontinuities and occlusions all over every view, and no sky or wall end in
  sight.

Everything is a pure function of ``(seed, views, size, kind)``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..scene.model import View
from .primitives import Box, Cylinder, Primitive, Quad, Sphere
from .textures import Material, SolidTexture, random_material

KINDS = ("objects", "room", "facade", "street", "relief")

X, Y, Z = np.eye(3)


@dataclass
class SyntheticScene:
    """A scene that can be ray cast: surfaces, their textures, the light and the cameras."""

    kind: str
    seed: int
    primitives: list[Primitive]
    materials: list[Material]
    texture: SolidTexture
    views: list[View]
    light: np.ndarray
    """(3,) unit vector towards the light (world)."""
    ambient: float = 0.35
    sky: tuple[float, float, float] = (0.72, 0.8, 0.9)
    info: dict = field(default_factory=dict)

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """World bounding box of all primitives."""
        boxes = [p.aabb() for p in self.primitives]
        return np.min([b[0] for b in boxes], 0), np.max([b[1] for b in boxes], 0)


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray = Z) -> np.ndarray:
    """(4,4) world-to-camera pose of a camera at ``center`` (3,) looking at ``target`` (3,),
    image y pointing away from ``up`` (x right, y down, z forward)."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ center
    return T


def intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """(3,3) K with square pixels, horizontal field of view ``hfov_deg`` and the principal point
    at the image centre, in our convention (top-left pixel centre at (0,0))."""
    f = width / 2 / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _wall(center, u, v, half) -> Quad:
    return Quad(center=center, u=u, v=v, half=half)


def _views(centers: list[np.ndarray], targets: list[np.ndarray], K: np.ndarray, size) -> list[View]:
    w, h = size
    return [View(name=f"{i:04d}.png", image_path=Path("images") / f"{i:04d}.png", width=w, height=h,
                 K=K, T=look_at(c, t), camera_id=1)
            for i, (c, t) in enumerate(zip(centers, targets))]


def _arc(rng, n: int, target, radius, height, step_deg: float = 12.0):
    """Camera centres on an arc around ``target`` (3,), with jitter; returns centres, targets."""
    span = min(np.radians(step_deg) * (n - 1), 2 * np.pi * (n - 1) / max(n, 1))
    a0 = rng.uniform(0, 2 * np.pi)
    centers, targets = [], []
    for i in range(n):
        a = a0 - span / 2 + (span * i / (n - 1) if n > 1 else 0) + rng.uniform(-1, 1) * np.radians(1.5)
        r = radius * rng.uniform(0.96, 1.04)
        z = height + rng.uniform(-0.1, 0.1)
        centers.append(np.array([target[0] + r * np.cos(a), target[1] + r * np.sin(a), z]))
        targets.append(np.asarray(target, float) + rng.uniform(-0.08, 0.08, 3))
    return centers, targets


def _place(rng, radius_max: float, footprint: float, placed: list, gap: float = 0.08,
           avoid: list | None = None, tries: int = 200):
    """A random (x, y) within ``radius_max`` whose disc of radius ``footprint`` keeps ``gap``
    from the discs in ``placed`` [(x, y, r)] and from the points ``avoid``; None if none found."""
    for _ in range(tries):
        r = radius_max * np.sqrt(rng.uniform(0, 1))
        a = rng.uniform(0, 2 * np.pi)
        x, y = r * np.cos(a), r * np.sin(a)
        if all(np.hypot(x - px, y - py) > footprint + pr + gap for px, py, pr in placed) and \
                all(np.hypot(x - ax, y - ay) > footprint + 0.4 for ax, ay in (avoid or [])):
            return x, y
    return None


def _objects(rng, n_views: int, K, size):
    mats: list[Material] = [random_material(rng, 0.45), random_material(rng, 0.8)]  # ground, walls
    S, Hw = 6.0, 4.0
    prims: list[Primitive] = [Quad(center=[0, 0, 0], u=X, v=Y, half=[S, S], material=0, name="ground")]
    prims += [_wall([0, S, Hw / 2], X, Z, [S, Hw / 2]), _wall([0, -S, Hw / 2], -X, Z, [S, Hw / 2]),
              _wall([S, 0, Hw / 2], -Y, Z, [S, Hw / 2]), _wall([-S, 0, Hw / 2], Y, Z, [S, Hw / 2])]
    for w, name in zip(prims[1:], ("wall_n", "wall_s", "wall_e", "wall_w")):
        w.material, w.name = 1, name
    placed: list = []
    n_obj = int(rng.integers(7, 11))
    kinds = ["box", "sphere", "cylinder", "log"]
    for i in range(n_obj):
        kind = kinds[i % 4] if i < 4 else kinds[int(rng.integers(0, 4))]
        mats.append(random_material(rng, rng.uniform(0.22, 0.38)))
        m = len(mats) - 1
        if kind == "box":
            half = np.array([rng.uniform(0.18, 0.5), rng.uniform(0.18, 0.5), rng.uniform(0.15, 0.55)])
            fp = float(np.hypot(half[0], half[1]))
        elif kind == "sphere":
            rad = rng.uniform(0.2, 0.5)
            fp = rad
        elif kind == "cylinder":
            rad, hh = rng.uniform(0.15, 0.38), rng.uniform(0.2, 0.65)
            fp = rad
        else:
            rad, hh = rng.uniform(0.13, 0.28), rng.uniform(0.3, 0.6)
            fp = float(np.hypot(rad, hh))
        xy = _place(rng, 2.1, fp, placed)
        if xy is None:
            continue
        placed.append((xy[0], xy[1], fp))
        yaw = rng.uniform(0, np.pi)
        if kind == "box":
            prims.append(Box(center=[xy[0], xy[1], half[2]], half=half, rot=_rot_z(yaw), hide_bottom=True,
                             material=m, name=f"box{i}"))
            if rng.uniform() < 0.5:  # a ball on top
                r2 = min(half[0], half[1]) * rng.uniform(0.5, 0.9)
                mats.append(random_material(rng, rng.uniform(0.18, 0.3)))
                prims.append(Sphere(center=[xy[0], xy[1], 2 * half[2] + r2], radius=r2, material=len(mats) - 1,
                                    name=f"ball_on_box{i}"))
        elif kind == "sphere":
            prims.append(Sphere(center=[xy[0], xy[1], rad], radius=rad, material=m, name=f"sphere{i}"))
        elif kind == "cylinder":
            prims.append(Cylinder(center=[xy[0], xy[1], hh], radius=rad, half_height=hh, hide_bottom=True,
                                  material=m, name=f"cylinder{i}"))
        else:  # lying on the ground, axis horizontal
            rot = _rot_z(yaw) @ np.array([[0, 0, 1.0], [0, 1, 0], [-1, 0, 0]])  # local z -> world x, yawed
            prims.append(Cylinder(center=[xy[0], xy[1], rad], radius=rad, half_height=hh, rot=rot,
                                  material=m, name=f"log{i}"))
    centers, targets = _arc(rng, n_views, np.array([0, 0, 0.3]), 4.2 * rng.uniform(0.92, 1.08),
                            2.0 * rng.uniform(0.85, 1.15))
    return prims, mats, _views(centers, targets, K, size)


def _room(rng, n_views: int, K, size):
    W, D, H = rng.uniform(7, 9), rng.uniform(5.6, 7), rng.uniform(2.6, 3.2)
    mats = [random_material(rng, 0.4), random_material(rng, 0.6), random_material(rng, 0.6)]  # floor, walls, ceiling
    a, b = W / 2, D / 2
    prims: list[Primitive] = [
        Quad(center=[0, 0, 0], u=X, v=Y, half=[a, b], material=0, name="floor"),
        Quad(center=[0, 0, H], u=X, v=-Y, half=[a, b], material=2, name="ceiling"),
        Quad(center=[0, b, H / 2], u=X, v=Z, half=[a, H / 2], material=1, name="wall_n"),
        Quad(center=[0, -b, H / 2], u=-X, v=Z, half=[a, H / 2], material=1, name="wall_s"),
        Quad(center=[a, 0, H / 2], u=-Y, v=Z, half=[b, H / 2], material=1, name="wall_e"),
        Quad(center=[-a, 0, H / 2], u=Y, v=Z, half=[b, H / 2], material=1, name="wall_w"),
    ]
    radius = min(a, b) - 0.9
    centers, targets = _arc(rng, n_views, np.array([0, 0, 0.9]), radius, 1.5, step_deg=12.0)
    cams_xy = [(c[0], c[1]) for c in centers]

    def new_mat(lam):
        mats.append(random_material(rng, lam))
        return len(mats) - 1

    # table in the middle: top + 4 legs, an object on it
    tw, td, th = rng.uniform(0.5, 0.8), rng.uniform(0.35, 0.55), rng.uniform(0.7, 0.8)
    m = new_mat(0.3)
    yaw = rng.uniform(0, np.pi)
    Rz = _rot_z(yaw)
    top_t = 0.04
    prims.append(Box(center=[0, 0, th - top_t], half=[tw, td, top_t], rot=Rz, material=m, name="table_top"))
    for sx in (-1, 1):
        for sy in (-1, 1):
            p = Rz @ np.array([sx * (tw - 0.08), sy * (td - 0.08), 0])
            hl = (th - 2 * top_t) / 2
            prims.append(Cylinder(center=[p[0], p[1], hl], radius=0.035, half_height=hl, hide_bottom=True,
                                  hide_top=True, material=m, name="table_leg"))
    bh = rng.uniform(0.1, 0.2)
    c = Rz @ np.array([0.3 * tw, 0, 0]) + [0, 0, th + bh]
    prims.append(Box(center=c, half=[0.15, 0.12, bh], rot=_rot_z(rng.uniform(0, np.pi)),
                     hide_bottom=True, material=new_mat(0.2), name="box_on_table"))
    r = rng.uniform(0.09, 0.14)
    c = Rz @ np.array([-0.55 * tw, 0, 0]) + [0, 0, th + r]
    prims.append(Sphere(center=c, radius=r, material=new_mat(0.18), name="ball_on_table"))
    placed = [(0.0, 0.0, float(np.hypot(tw, td)))]
    # cabinets against the walls (their backs touch the wall)
    for k in range(int(rng.integers(3, 6))):
        side = int(rng.integers(0, 4))
        cw, cd, ch = rng.uniform(0.3, 0.7), rng.uniform(0.2, 0.3), rng.uniform(0.4, 1.0)
        along = rng.uniform(-1, 1) * ((a if side < 2 else b) - cw - 0.1)
        if side == 0:
            c, half = [along, b - cd, ch], [cw, cd, ch]
        elif side == 1:
            c, half = [along, -b + cd, ch], [cw, cd, ch]
        elif side == 2:
            c, half = [a - cd, along, ch], [cd, cw, ch]
        else:
            c, half = [-a + cd, along, ch], [cd, cw, ch]
        fp = float(np.hypot(half[0], half[1]))
        if any(np.hypot(c[0] - px, c[1] - py) < fp + pr + 0.05 for px, py, pr in placed) or \
                any(abs(c[0] - x) < half[0] + 0.35 and abs(c[1] - y) < half[1] + 0.35 for x, y in cams_xy):
            continue
        placed.append((c[0], c[1], fp))
        prims.append(Box(center=c, half=half, hide_bottom=True, material=new_mat(0.3), name=f"cabinet{k}"))
    # stools and balls on the floor, away from the cameras
    for k in range(int(rng.integers(3, 6))):
        if k % 2 == 0:
            rad, hh = rng.uniform(0.15, 0.25), rng.uniform(0.2, 0.3)
            xy = _place(rng, min(a, b) - 0.3, rad, placed, avoid=cams_xy)
            if xy is not None:
                placed.append((xy[0], xy[1], rad))
                prims.append(Cylinder(center=[xy[0], xy[1], hh], radius=rad, half_height=hh, hide_bottom=True,
                                      material=new_mat(0.22), name=f"stool{k}"))
        else:
            rad = rng.uniform(0.12, 0.3)
            xy = _place(rng, min(a, b) - 0.3, rad, placed, avoid=cams_xy)
            if xy is not None:
                placed.append((xy[0], xy[1], rad))
                prims.append(Sphere(center=[xy[0], xy[1], rad], radius=rad, material=new_mat(0.2), name=f"ball{k}"))
    return prims, mats, _views(centers, targets, K, size)


def _facade(rng, n_views: int, K, size):
    floors = int(rng.integers(2, 4))
    fh = rng.uniform(2.8, 3.3)  # floor height
    H = floors * fh + 0.8
    dist = rng.uniform(7.0, 8.5)
    step = rng.uniform(0.55, 0.8)
    span = step * (n_views - 1) / 2
    half_w = span + 1.2 * dist + 1.0  # the view never sees the façade's ends
    bay = rng.uniform(2.2, 2.8)
    n_bays = int(np.ceil(2 * half_w / bay))
    half_w = n_bays * bay / 2
    mats = [random_material(rng, 0.5), random_material(rng, 0.45), random_material(rng, 0.3),
            random_material(rng, 0.25), random_material(rng, 0.25)]  # street, wall, stone, glass, metal
    glass = mats[3]
    glass.dark, glass.light = (0.05, 0.07, 0.1), (0.35, 0.42, 0.5)
    prims: list[Primitive] = [
        Quad(center=[0, -dist - 4, 0], u=X, v=Y, half=[half_w, dist + 4], material=0, name="street"),
        Quad(center=[0, 0, H / 2], u=X, v=Z, half=[half_w, H / 2], material=1, name="wall"),
    ]

    def box(c, half, m, name, hide_bottom=False):
        prims.append(Box(center=c, half=half, material=m, name=name, hide_bottom=hide_bottom))

    plinth_h, plinth_d = 0.5, rng.uniform(0.15, 0.3)
    box([0, -plinth_d, plinth_h / 2], [half_w, plinth_d, plinth_h / 2], 2, "plinth", hide_bottom=True)
    cornice_h, cornice_d = 0.35, rng.uniform(0.35, 0.6)
    box([0, -cornice_d, H - cornice_h / 2], [half_w, cornice_d, cornice_h / 2], 2, "cornice")
    pil_w, pil_d = 0.22, rng.uniform(0.1, 0.2)
    for i in range(n_bays + 1):
        x = -half_w + i * bay
        x = np.clip(x, -half_w + pil_w, half_w - pil_w)
        z0, z1 = plinth_h, H - cornice_h
        box([x, -pil_d, (z0 + z1) / 2], [pil_w, pil_d, (z1 - z0) / 2], 2, f"pilaster{i}")
    ww, wh = bay * rng.uniform(0.22, 0.3), fh * rng.uniform(0.25, 0.32)  # window half sizes
    balcony_floor = 1 if floors > 1 else -1
    for f in range(floors):
        zc = f * fh + plinth_h + fh * 0.5
        if f > 0:  # band between floors, between the pilasters
            for i in range(n_bays):
                xc = -half_w + (i + 0.5) * bay
                box([xc, -0.08, f * fh + plinth_h], [bay / 2 - pil_w, 0.08, 0.1], 2, f"band{f}_{i}")
        for i in range(n_bays):
            xc = -half_w + (i + 0.5) * bay
            if f == 0 and i == n_bays // 2:  # a door with two columns
                box([xc, -0.02, plinth_h + 1.1], [ww * 1.2, 0.02, 1.1], 4, "door")
                col_y = -2 * max(plinth_d, pil_d) - 0.3
                for s in (-1, 1):
                    prims.append(Cylinder(center=[xc + s * (ww * 1.2 + 0.35), col_y, 1.3], radius=0.16,
                                          half_height=1.3, hide_bottom=True, material=2, name="column"))
                continue
            box([xc, -0.015, zc], [ww, 0.015, wh], 3, f"pane{f}_{i}")
            box([xc, -0.12, zc - wh - 0.05], [ww + 0.1, 0.12, 0.05], 2, f"sill{f}_{i}")
            box([xc, -0.06, zc + wh + 0.08], [ww + 0.06, 0.06, 0.08], 2, f"lintel{f}_{i}")
            if f == balcony_floor and i % 2 == 1:  # slab under the sill, railing on its front edge
                slab_z, bw = zc - wh - 0.25, min(ww + 0.25, bay / 2 - pil_w)
                box([xc, -0.4, slab_z], [bw, 0.4, 0.05], 4, f"balcony{i}")
                box([xc, -0.78, slab_z + 0.5], [bw, 0.02, 0.45], 4, f"railing{i}", hide_bottom=True)
    centers, targets = [], []
    for i in range(n_views):
        x = -span + (2 * span * i / (n_views - 1) if n_views > 1 else 0) + rng.uniform(-0.05, 0.05)
        centers.append(np.array([x, -dist * rng.uniform(0.97, 1.03), 1.6 + rng.uniform(-0.08, 0.08)]))
        targets.append(np.array([0.5 * x, 0.0, 2.8]) + rng.uniform(-0.08, 0.08, 3))
    return prims, mats, _views(centers, targets, K, size)


RELIEF_RECESS = (0.25, 0.5)
"""Depth range (m) of the ``relief`` kind's openings: from the wall face back to the glass."""


def _wall_reach(views: list[View]) -> tuple[float, float]:
    """Largest |x| and largest z at which the rays through the image corners of ``views`` meet
    the plane y = 0 (the corners bound what a view sees of a plane): a wall on that plane that
    covers both shows no end and no sky. inf where a corner ray does not reach the plane."""
    x_max = z_max = 0.0
    for v in views:
        Ki = np.linalg.inv(v.K)
        for px in (-0.5, v.width - 0.5):
            for py in (-0.5, v.height - 0.5):
                d = v.R.T @ (Ki @ np.array([px, py, 1.0]))
                if d[1] < 1e-3:
                    return np.inf, np.inf
                p = v.center - v.center[1] / d[1] * d
                x_max, z_max = max(x_max, abs(p[0])), max(z_max, p[2])
    return x_max, z_max


def _wall_pieces(holes: list[tuple[float, float, float, float]], half_w: float, height: float):
    """Rectangles (x0, x1, z0, z1) tiling [-half_w, half_w] x [0, height] around the rectangular
    ``holes`` (x0, x1, z0, z1): vertical strips between the holes' x edges, each cut at the holes
    crossing it; neighbouring strips cut alike are merged (the piers between window columns)."""
    xs = sorted({-half_w, half_w} | {x for h in holes for x in h[:2]})
    strips: list[list] = []
    for a, b in zip(xs[:-1], xs[1:]):
        z, cuts = 0.0, []
        for z0, z1 in sorted((h[2], h[3]) for h in holes if h[0] <= a and h[1] >= b):
            if z0 > z:
                cuts.append((z, z0))
            z = max(z, z1)
        if z < height:
            cuts.append((z, height))
        if strips and strips[-1][2] == cuts:
            strips[-1][1] = b
        else:
            strips.append([a, b, cuts])
    return [(a, b, z0, z1) for a, b, cuts in strips for z0, z1 in cuts]


def _relief(rng, n_views: int, K, size):
    """A façade of deep relief: the wall is built from pieces around real openings, each opening
    recessed RELIEF_RECESS into it (reveals on its four sides, glass or a door at the back,
    window frames around the glass), sills projecting below the windows, pilasters between the
    bays, balconies (slab and railing) on some bays, canopies over the ground floor and a deep
    cornice. Cameras walk along
    it as ``_facade``'s do; the wall is as wide and as tall as the views need, so no view sees
    its ends or the sky (for images no taller than about twice their width)."""
    fh = rng.uniform(2.9, 3.2)  # floor height
    dist = rng.uniform(7.0, 8.5)
    step = rng.uniform(0.55, 0.8)
    span = step * (n_views - 1) / 2
    centers, targets = [], []
    for i in range(n_views):
        x = -span + 2 * span * i / (n_views - 1) + rng.uniform(-0.05, 0.05)
        centers.append(np.array([x, -dist * rng.uniform(0.97, 1.03), 1.6 + rng.uniform(-0.08, 0.08)]))
        targets.append(np.array([0.5 * x, 0.0, 3.6]) + rng.uniform(-0.08, 0.08, 3))
    views = _views(centers, targets, K, size)
    x_need, z_need = (min(r, 40.0) for r in _wall_reach(views))  # capped: very tall images see the sky
    bay = rng.uniform(2.2, 2.7)
    n_bays = int(np.ceil(2 * (x_need + 1.0) / bay))
    half_w = n_bays * bay / 2
    plinth_h, plinth_d = 0.6, rng.uniform(0.12, 0.2)
    attic = 0.35
    cornice_h, cornice_d = rng.uniform(0.3, 0.4), rng.uniform(0.4, 0.8)
    # as many floors as keep the cornice in sight, a parapet above it up to where the views reach
    floors = int(np.clip((z_need - 0.3 - plinth_h - attic - cornice_h) // fh, 2, 10))
    top = plinth_h + floors * fh  # the top floor's ceiling
    H = max(top + attic + cornice_h + 0.6, z_need + 0.3)
    mats = [random_material(rng, 0.5), random_material(rng, 0.45), random_material(rng, 0.3),
            random_material(rng, 0.25), random_material(rng, 0.2)]  # street, wall, stone, glass, metal
    glass = mats[3]  # dark and weakly textured
    glass.dark, glass.light, glass.gain = (0.05, 0.07, 0.1), (0.35, 0.42, 0.5), 1.0
    glass.patch_amount, glass.dot_amount = 0.25, 0.2
    prims: list[Primitive] = [
        Quad(center=[0, -dist - 4, 0], u=X, v=Y, half=[half_w, dist + 4], material=0, name="street")]

    def box(lo, hi, m, name, surface="", hide_bottom=False):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        prims.append(Box(center=(lo + hi) / 2, half=(hi - lo) / 2, material=m, name=name, surface=surface,
                         hide_bottom=hide_bottom))

    def quad(center, u, v, half, m, name, surface=""):
        prims.append(Quad(center=center, u=u, v=v, half=half, material=m, name=name, surface=surface))

    ww, wh = bay * rng.uniform(0.25, 0.3), fh * rng.uniform(0.25, 0.28)  # window half sizes
    sill_z, sill_d = rng.uniform(0.7, 0.8), rng.uniform(0.1, 0.2)  # window bottom above the floor; sill projection
    balcony_d = rng.uniform(0.8, 1.1)
    fw, fd = 0.06, 0.08  # frame width and depth
    door = n_bays // 2
    openings = []  # (kind, x0, x1, z0, z1, recess, tag)
    for f in range(floors):
        z_f = plinth_h + f * fh
        for i in range(n_bays):
            xc = -half_w + (i + 0.5) * bay
            if f == 0 and i == door:
                hx = min(ww * 1.15, bay / 2 - 0.35)
                openings.append(("door", xc - hx, xc + hx, 0.0, plinth_h + 2.0, rng.uniform(*RELIEF_RECESS), "door"))
                continue
            kind = "balcony" if f > 0 and rng.uniform() < 0.5 else "window"
            z0 = z_f if kind == "balcony" else z_f + sill_z
            openings.append((kind, xc - ww, xc + ww, z0, z_f + sill_z + 2 * wh, rng.uniform(*RELIEF_RECESS), f"{f}_{i}"))
    for k, (x0, x1, z0, z1) in enumerate(_wall_pieces([o[1:5] for o in openings], half_w, H)):
        quad([(x0 + x1) / 2, 0, (z0 + z1) / 2], X, Z, [(x1 - x0) / 2, (z1 - z0) / 2], 1, f"wall{k}", "wall")
    dx0, dx1 = next(o[1:3] for o in openings if o[0] == "door")
    box([-half_w, -plinth_d, 0], [dx0, 0, plinth_h], 2, "plinth_l", "plinth", hide_bottom=True)
    box([dx1, -plinth_d, 0], [half_w, 0, plinth_h], 2, "plinth_r", "plinth", hide_bottom=True)
    box([-half_w, -cornice_d, top + attic], [half_w, 0, top + attic + cornice_h], 2, "cornice")
    pil_w, pil_d = rng.uniform(0.12, 0.16), rng.uniform(0.22, 0.3)  # pilasters between the bays
    for i in range(n_bays + 1):
        x = np.clip(-half_w + i * bay, -half_w + pil_w, half_w - pil_w)
        box([x - pil_w, -pil_d, 0], [x + pil_w, 0, top + attic], 2, f"pilaster{i}", hide_bottom=True)
    for kind, x0, x1, z0, z1, d, tag in openings:
        xc, zc, hx, hz = (x0 + x1) / 2, (z0 + z1) / 2, (x1 - x0) / 2, (z1 - z0) / 2
        # reveals (the hole's inner sides, wall material, facing into the hole), then the back
        quad([x0, d / 2, zc], Y, Z, [d / 2, hz], 1, f"reveal_l{tag}", "wall")
        quad([x1, d / 2, zc], -Y, Z, [d / 2, hz], 1, f"reveal_r{tag}", "wall")
        quad([xc, d / 2, z1], Y, X, [d / 2, hx], 1, f"reveal_t{tag}", "wall")
        quad([xc, d / 2, z0], X, Y, [hx, d / 2], 1, f"reveal_b{tag}", "wall")
        quad([xc, d, zc], X, Z, [hx, hz], 4 if kind == "door" else 3, "door" if kind == "door" else f"glass{tag}")
        # frame: a thin box on each side of the glass (none under a door), a transom, a mullion
        y0, y1, fr = d - fd, d + 0.002, f"frame{tag}"
        box([x0 - 0.002, y0, z0 - 0.002], [x0 + fw, y1, z1 + 0.002], 4, f"frame_l{tag}", fr)
        box([x1 - fw, y0, z0 - 0.002], [x1 + 0.002, y1, z1 + 0.002], 4, f"frame_r{tag}", fr)
        box([x0 + fw, y0, z1 - fw], [x1 - fw, y1, z1 + 0.002], 4, f"frame_t{tag}", fr)
        if kind != "door":
            box([x0 + fw, y0, z0 - 0.002], [x1 - fw, y1, z0 + fw], 4, f"frame_b{tag}", fr)
            zt = z1 - min(0.5, 0.3 * (z1 - z0))
            box([x0 + fw, y0, zt - fw / 2], [x1 - fw, y1, zt + fw / 2], 4, f"transom{tag}", fr)
            if 2 * hx > 1.1:
                box([xc - fw / 2, y0, z0 + fw], [xc + fw / 2, y1, zt - fw / 2], 4, f"mullion{tag}", fr)
        if kind == "window":
            box([x0 - 0.08, -sill_d, z0 - 0.07], [x1 + 0.08, 0, z0], 2, f"sill{tag}")
        if kind == "balcony":  # slab level with the door's bottom, railing of posts under a handrail
            bw, rl = min(hx + 0.45, bay / 2 - pil_w - 0.03), f"railing{tag}"
            box([xc - bw, -balcony_d, z0 - 0.15], [xc + bw, 0, z0], 2, f"balcony{tag}")
            box([xc - bw, -balcony_d, z0 + 0.92], [xc + bw, -balcony_d + 0.06, z0 + 0.98], 4, f"handrail{tag}", rl)
            for s in (-1, 1):
                xs = sorted((xc + s * bw, xc + s * (bw - 0.06)))
                box([xs[0], -balcony_d, z0 + 0.92], [xs[1], 0, z0 + 0.98], 4, f"handrail{tag}", rl)
            n_posts = int(2 * bw / 0.2) + 1
            for k, x in enumerate(np.linspace(xc - bw + 0.03, xc + bw - 0.03, n_posts)):
                box([x - 0.02, -balcony_d + 0.01, z0], [x + 0.02, -balcony_d + 0.05, z0 + 0.92], 4,
                    f"post{tag}_{k}", rl, hide_bottom=True)
            for s in (-1, 1):
                for k, y in enumerate(np.linspace(-balcony_d, 0, 4)[1:-1]):
                    x = xc + s * (bw - 0.03)
                    box([x - 0.02, y - 0.02, z0], [x + 0.02, y + 0.02, z0 + 0.92], 4, f"post{tag}_s{s}{k}", rl,
                        hide_bottom=True)
        if kind == "door" or (z0 < plinth_h + fh and rng.uniform() < 0.6):  # canopies on the ground floor
            depth = rng.uniform(0.4, 0.8)
            box([x0 - 0.25, -depth, z1 + 0.1], [x1 + 0.25, 0, z1 + 0.18], 4, f"canopy{tag}")
    return prims, mats, views


STREET_STEP = 1.0
"""Distance between consecutive cameras of the ``street`` kind (world units, metres)."""
STREET_DISTANCE = 8.0
"""Distance of the ``street`` cameras from the building line."""


def _street(rng, n_views: int, K, size):
    """A straight street along x: buildings on the line y = 0 (façades facing -y), cameras
    walking along y = -STREET_DISTANCE looking at them, STREET_STEP apart, with jitter."""
    length = STREET_STEP * (n_views - 1)
    x_lo, x_hi = -length / 2 - 1.3 * STREET_DISTANCE - 2, length / 2 + 1.3 * STREET_DISTANCE + 2
    mats = [random_material(rng, 0.5), random_material(rng, 0.3), random_material(rng, 0.25)]  # street, stone, glass
    mats[2].dark, mats[2].light = (0.05, 0.07, 0.1), (0.35, 0.42, 0.5)
    walls = [random_material(rng, rng.uniform(0.35, 0.55)) for _ in range(6)]  # one per building, cycled
    first_wall = len(mats)
    mats += walls
    prims: list[Primitive] = [Quad(center=[(x_lo + x_hi) / 2, -STREET_DISTANCE - 4, 0], u=X, v=Y,
                                   half=[(x_hi - x_lo) / 2, STREET_DISTANCE + 6], material=0, name="street")]

    def box(c, half, m, name, hide_bottom=False):
        prims.append(Box(center=c, half=half, material=m, name=name, hide_bottom=hide_bottom))

    x, b, prev = x_lo, 0, None
    while x < x_hi:
        w = rng.uniform(7.0, 14.0)
        floors = int(rng.integers(2, 5))
        fh = rng.uniform(2.8, 3.4)
        H = floors * fh + 0.6
        y0 = -rng.uniform(0.0, 0.8)  # setback of the façade
        wall = first_wall + int(rng.integers(0, len(walls)))
        xc = x + w / 2
        prims.append(Quad(center=[xc, y0, H / 2], u=X, v=Z, half=[w / 2, H / 2], material=wall, name=f"wall{b}"))
        if prev is not None and abs(prev[0] - y0) > 1e-3:  # the side wall between two setbacks
            (fy, fH, fm) = prev if prev[0] < y0 else (y0, H, wall)  # it belongs to the front building
            prims.append(Quad(center=[x, (fy + max(prev[0], y0)) / 2, fH / 2], u=Y, v=Z,
                              half=[abs(prev[0] - y0) / 2, fH / 2], material=fm, name=f"side{b}"))
        prev = (y0, H, wall)
        box([xc, y0 - 0.15, H - 0.15], [w / 2, 0.15 + rng.uniform(0, 0.3), 0.15], 1, f"cornice{b}")
        box([xc, y0 - 0.1, 0.25], [w / 2, 0.1 + rng.uniform(0, 0.15), 0.25], 1, f"plinth{b}", hide_bottom=True)
        n_bays = max(2, int(w / rng.uniform(2.0, 3.0)))
        bay = w / n_bays
        ww, wh = bay * rng.uniform(0.2, 0.32), fh * rng.uniform(0.22, 0.32)
        depth = rng.uniform(0.03, 0.12)
        for f in range(floors):
            zc = 0.5 + f * fh + fh * 0.5
            for i in range(n_bays):
                bx = x + (i + 0.5) * bay
                if f == 0 and i == n_bays // 2:
                    box([bx, y0 - 0.02, 0.5 + 1.05], [ww * 1.1, 0.02, 1.05], 2, f"door{b}")
                    continue
                box([bx, y0 - 0.015, zc], [ww, 0.015, wh], 2, f"pane{b}_{f}_{i}")
                box([bx, y0 - depth, zc - wh - 0.05], [ww + 0.08, depth, 0.05], 1, f"sill{b}_{f}_{i}")
        x += w
        b += 1
    centers, targets = [], []
    for i in range(n_views):
        cx = -length / 2 + STREET_STEP * i + rng.uniform(-0.05, 0.05)
        centers.append(np.array([cx, -STREET_DISTANCE + rng.uniform(-0.1, 0.1), 1.6 + rng.uniform(-0.08, 0.08)]))
        targets.append(np.array([cx + rng.uniform(-0.6, 0.6), 0.0, 2.4 + rng.uniform(-0.3, 0.3)]))
    return prims, mats, _views(centers, targets, K, size)


def build_scene(seed: int = 0, views: int = 10, size: tuple[int, int] = (320, 240),
                kind: str = "objects") -> SyntheticScene:
    """The deterministic scene of ``(seed, views, size, kind)``; nothing is rendered yet."""
    if kind not in KINDS:
        raise InputError(f"unknown synthetic scene kind '{kind}'", fix=f"use one of: {', '.join(KINDS)}")
    if views < 2:
        raise InputError(f"a synthetic scene needs at least 2 views, got {views}", fix="pass --views 2 or more")
    w, h = int(size[0]), int(size[1])
    if w < 16 or h < 16:
        raise InputError(f"image size {w}x{h} is too small", fix="pass --size WxH with both sides >= 16")
    rng = np.random.default_rng([int(seed), KINDS.index(kind)])
    hfov = {"objects": 60.0, "room": 70.0, "facade": 62.0, "street": 62.0, "relief": 62.0}[kind] \
        * rng.uniform(0.95, 1.05)
    K = intrinsics(w, h, hfov)
    prims, mats, cams = {"objects": _objects, "room": _room, "facade": _facade,
                         "street": _street, "relief": _relief}[kind](rng, views, K, (w, h))
    az = rng.uniform(0, 2 * np.pi)
    light = np.array([0.5 * np.cos(az), 0.5 * np.sin(az), 0.85]) if kind not in ("facade", "street", "relief") \
        else np.array([0.35 * np.cos(az), -0.6, 0.7])
    light /= np.linalg.norm(light)
    first: dict[str, int] = {}  # pieces of one surface share the texture domain of its first piece
    domain = [first.setdefault(p.surface, k) if p.surface else k for k, p in enumerate(prims)]
    texture = SolidTexture(mats, len(prims), [p.material for p in prims], seed=int(seed), domain=domain)
    return SyntheticScene(kind=kind, seed=int(seed), primitives=prims, materials=mats, texture=texture,
                          views=cams, light=light, info={"hfov_deg": hfov})
