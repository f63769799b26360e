"""Scene preparation: per-view depth ranges and ranked source views, from the sparse points.

**Depth range** of a view: the z-depths of the sparse points it observes, their
``depth_percentiles`` (1st and 99th by default, robust to a few bad points) widened on both
sides by ``depth_margin`` (25 %) of their spread, ``pad = margin * max(hi - lo, 0.1 * hi)``
(the 0.1·hi floor keeps a frontal plane from getting a zero-width range), and the near plane
kept at or above half the low percentile::

    near = max(lo - pad, lo / 2),  far = hi + pad

A view that observes fewer than ``min_points`` points borrows, in this order: the points its
source views observe, then every sparse point in front of it and inside its image, then the
median range of the other views; the report says which, and warns.

**View selection** follows MVSNet's ``colmap2mvsnet``: the score of a view pair is the sum, over
the sparse points both observe, of a piecewise Gaussian of the triangulation angle θ (degrees)
between the two viewing rays::

    score(i, j) = Σ_p exp(-(θ_p - θ0)² / (2 σ²)),  σ = σ1 if θ_p <= θ0 else σ2

(θ0 = 5°, σ1 = 1, σ2 = 10). Each view keeps every view it shares a point with, best score first
(views sharing no point are never sources): its full ranked list, which each consumer cuts to its
own count (``num_src``). The sum is vectorised over all (point, view, view) triples in
bounded-memory chunks, so thousands of views and a million observations take seconds.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import InputError, WorkspaceError
from ..sfm.config import MAX_FEATURES
from ..stage import option_name
from ..utils.limits import MAX_SOURCES, check_float, check_int
from .model import Scene

MIN_SPAN_FRACTION = 0.1
"""The depth-range padding is computed from at least this fraction of the far percentile."""
MAX_DEPTH_NUM = 100_000
"""Most depth planes ``--depth-num`` may write into the cam files."""


@dataclass
class PrepareConfig:
    """Options of scene preparation (hashed into the prepare stage's ``stage.json``)."""

    num_src: int = 10
    """Best-ranked source views used per view (1 .. 1000): depth compares each view with them, fusion
    checks its pixels against them, scene preparation lists them and lends their sparse points to a
    view observing fewer than --min-points."""
    theta0: float = 5.0
    """View selection: the preferred triangulation angle in degrees (MVSNet: 5)."""
    sigma1: float = 1.0
    """View selection: Gaussian width in degrees for angles below theta0 (MVSNet: 1)."""
    sigma2: float = 10.0
    """View selection: Gaussian width in degrees for angles above theta0 (MVSNet: 10)."""
    depth_percentiles: tuple[float, float] = (1.0, 99.0)
    """Percentiles of the observed points' depths that bound a view's depth range."""
    depth_margin: float = 0.25
    """Padding on each side of the percentile range, as a fraction of its spread."""
    min_points: int = 20
    """A view observing fewer points gets its range from its neighbours' or all points."""
    depth_num: int = 192
    """Depth planes written into the MVSNet cam files (DEPTH_NUM; sets DEPTH_INTERVAL)."""

    def validate(self) -> None:
        """Raise InputError, naming the flag, for option values that cannot work."""
        check_int("--num-src", self.num_src, 1, MAX_SOURCES,
                  fix="each view needs source views to compare with; the default is 10")
        lo, hi = self.depth_percentiles
        if not 0 <= lo < hi <= 100:
            raise InputError(f"--depth-percentiles must satisfy 0 <= low < high <= 100, got {lo:g} {hi:g}",
                             fix="the default is 1 99")
        check_float("--depth-margin", self.depth_margin, 0, 10, fix="a fraction of the range's spread; the default is 0.25")
        if not 0 <= self.theta0 < 180:
            raise InputError(f"--theta0 must be an angle in [0, 180) degrees, got {self.theta0}", fix="MVSNet uses 5")
        for name in ("sigma1", "sigma2"):
            check_float(option_name(name), getattr(self, name), 0, 180, low_open=True,
                        fix="a Gaussian width in degrees; MVSNet uses 1 and 10")
        check_int("--min-points", self.min_points, 1, MAX_FEATURES,
                  fix="a view observes at most --max-num-features points; the default is 20")
        check_int("--depth-num", self.depth_num, 2, MAX_DEPTH_NUM, fix="the default is 192")


# ----------------------------------------------------------------------------- geometry


def camera_centers(T: np.ndarray) -> np.ndarray:
    """World-to-camera poses (N,4,4) -> camera centres (N,3), ``-R^T t``."""
    R, t = T[:, :3, :3], T[:, :3, 3]
    return -np.einsum("nji,nj->ni", R, t)  # N,3


def point_depths(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """z-depths of world points (M,3) in the camera of pose T (4,4) -> (M,)."""
    return points @ T[2, :3] + T[2, 3]


def depth_range_from_depths(z: np.ndarray, percentiles: tuple[float, float] = (1.0, 99.0),
                            margin: float = 0.25) -> tuple[float, float]:
    """(near, far) of positive depths z (M,), M >= 1: padded percentiles (module docstring)."""
    z = z[z > 0]
    lo, hi = np.percentile(z, percentiles)
    pad = margin * max(hi - lo, MIN_SPAN_FRACTION * hi)
    return float(max(lo - pad, 0.5 * lo)), float(hi + pad)


def angle_score(theta: np.ndarray, theta0: float = 5.0, sigma1: float = 1.0, sigma2: float = 10.0) -> np.ndarray:
    """MVSNet's piecewise Gaussian of triangulation angles in degrees (any shape -> same shape)."""
    sigma = np.where(theta <= theta0, sigma1, sigma2)
    return np.exp(-((theta - theta0) ** 2) / (2.0 * sigma ** 2))


def observations(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """(view index (O,), point index (O,)) of every distinct observation, sorted by point then view."""
    n_points = 0 if scene.points is None else len(scene.points)
    views, pts = [], []
    for i, v in enumerate(scene.views):
        if v.point_ids is None or len(v.point_ids) == 0:
            continue
        ids = np.asarray(v.point_ids, dtype=np.int64)
        ids = ids[(ids >= 0) & (ids < n_points)]
        views.append(np.full(len(ids), i, dtype=np.int64))
        pts.append(ids)
    if not views:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    key = np.unique(np.concatenate(pts) * len(scene.views) + np.concatenate(views))  # sorted by point, view
    return key % len(scene.views), key // len(scene.views)


def pair_scores(centers: np.ndarray, points: np.ndarray, obs_view: np.ndarray, obs_point: np.ndarray,
                theta0: float = 5.0, sigma1: float = 1.0, sigma2: float = 10.0,
                chunk: int = 2_000_000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """View-selection scores of every view pair that shares points.

    centers (N,3) camera centres, points (P,3), observations (O,) sorted by point (as
    :func:`observations` returns them) -> (a (E,), b (E,), score (E,)) with a < b, one entry
    per pair sharing at least one point. ``chunk`` bounds the (point, pair) triples held at once.
    """
    n = len(centers)
    O = len(obs_view)
    if O < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    rays = centers[obs_view] - points[obs_point]  # O,3: point -> camera
    norm = np.linalg.norm(rays, axis=1, keepdims=True)
    rays = rays / np.where(norm > 0, norm, 1.0)  # O,3 unit (zero when degenerate)
    starts = np.flatnonzero(np.r_[True, obs_point[1:] != obs_point[:-1]])  # T track starts
    length = np.diff(np.r_[starts, O])  # T
    rank = np.arange(O) - np.repeat(starts, length)  # O, position inside its track
    partners = np.repeat(length, length) - 1 - rank  # O, later observations of the same point
    cum = np.cumsum(partners)
    bounds = np.searchsorted(cum, np.arange(chunk, cum[-1], chunk), side="right")
    keys, sums = [], []
    for i0, i1 in zip(np.r_[0, bounds], np.r_[bounds, O]):
        p = partners[i0:i1]
        total = int(p.sum())
        if total == 0:
            continue
        first = np.repeat(np.arange(i0, i1), p)  # K
        second = first + 1 + np.arange(total) - np.repeat(np.cumsum(p) - p, p)  # K
        cos = np.einsum("ij,ij->i", rays[first], rays[second])  # K
        theta = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))  # K
        w = angle_score(theta, theta0, sigma1, sigma2)  # K
        va, vb = obs_view[first], obs_view[second]
        key = np.minimum(va, vb) * n + np.maximum(va, vb)  # K
        uk, inv = np.unique(key, return_inverse=True)
        keys.append(uk)
        sums.append(np.bincount(inv, weights=w))
    if not keys:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    uk, inv = np.unique(np.concatenate(keys), return_inverse=True)
    score = np.bincount(inv, weights=np.concatenate(sums))
    return uk // n, uk % n, score


def rank_sources(num_views: int, a: np.ndarray, b: np.ndarray, score: np.ndarray) -> list[list[tuple[int, float]]]:
    """The ranked sources of each view from symmetric pair scores (a, b, score) (E,).

    Returns, per view, [(source index, score), ...] by decreasing score (ties: lower index
    first); pairs whose score is zero are dropped.
    """
    rows = np.concatenate([a, b])
    cols = np.concatenate([b, a])
    s = np.concatenate([score, score])
    keep = s > 0
    rows, cols, s = rows[keep], cols[keep], s[keep]
    order = np.lexsort((cols, -s, rows))
    rows, cols, s = rows[order], cols[order], s[order]
    out: list[list[tuple[int, float]]] = [[] for _ in range(num_views)]
    for r, c, v in zip(rows.tolist(), cols.tolist(), s.tolist()):
        out[r].append((c, v))
    return out


# ----------------------------------------------------------------------------- the scene


@dataclass
class PrepareReport:
    """Per-view results and warnings of :func:`prepare_scene`."""

    views: list[dict[str, Any]] = field(default_factory=list)
    """One entry per view: name, near, far, num_points, range_from, its best ``num_src`` sources [[name, score]]."""
    warnings: list[str] = field(default_factory=list)
    pairs_scored: int = 0
    """View pairs that share at least one sparse point."""

    def to_dict(self) -> dict:
        return {"views": self.views, "warnings": self.warnings, "pairs_scored": self.pairs_scored}


def _in_image(scene: Scene, i: int, pts: np.ndarray) -> np.ndarray:
    """Depths of the points (M,3) that lie in front of view i and project inside its image."""
    v = scene.views[i]
    cam = pts @ v.R.T + v.t  # M,3
    z = cam[:, 2]
    front = z > 0
    cam, z = cam[front], z[front]
    pix = cam @ v.K.T  # M,3
    x, y = pix[:, 0] / z, pix[:, 1] / z
    inside = (x >= -0.5) & (x <= v.width - 0.5) & (y >= -0.5) & (y <= v.height - 0.5)
    return z[inside]


def prepare_scene(scene: Scene, conf: PrepareConfig | None = None) -> PrepareReport:
    """Set ``depth_range`` and ``sources`` of every view of ``scene`` in place; return the report.

    Needs the sparse points (``scene.points`` and each view's ``point_ids``). A scene without
    them (e.g. read from an MVSNet folder) keeps the ranges and sources it already has;
    WorkspaceError if it has none.
    """
    conf = conf or PrepareConfig()
    conf.validate()
    report = PrepareReport()
    if not scene.views:
        raise WorkspaceError("the scene has no views", scene.root)
    names = [v.name for v in scene.views]
    obs_view, obs_point = observations(scene)
    if len(obs_view) == 0:
        if all(v.depth_range is not None for v in scene.views):
            report.warnings.append("the workspace has no sparse points: kept its own depth ranges and source views")
            report.views = [_view_entry(v, names, 0, "workspace", conf.num_src) for v in scene.views]
            return report
        raise WorkspaceError("the workspace has no sparse points and no depth ranges, so depth ranges and "
                             "source views cannot be computed", scene.root,
                             "use a COLMAP model with its 3D points (points3D.bin), or run `mvsrecon sfm`")

    points = np.asarray(scene.points, dtype=np.float64)
    T = np.stack([v.T for v in scene.views])  # N,4,4
    a, b, score = pair_scores(camera_centers(T), points, obs_view, obs_point,
                              conf.theta0, conf.sigma1, conf.sigma2)
    report.pairs_scored = int(len(score))
    sources = rank_sources(len(scene.views), a, b, score)
    for v, src in zip(scene.views, sources):
        v.sources = src
    lonely = [names[i] for i, s in enumerate(sources) if not s]
    if lonely:
        report.warnings.append(f"{len(lonely)} view(s) share no sparse point with any other view and get no "
                               f"source views: {', '.join(lonely[:10])}")

    # own points, grouped by view
    by_view = np.argsort(obs_view, kind="stable")
    counts = np.bincount(obs_view, minlength=len(scene.views))
    splits = np.split(obs_point[by_view], np.cumsum(counts)[:-1])
    ranges: list[tuple[float, float] | None] = [None] * len(scene.views)
    origin: list[str] = [""] * len(scene.views)
    num_points = [0] * len(scene.views)
    pending = []
    for i, ids in enumerate(splits):
        z = point_depths(scene.views[i].T, points[ids])
        z = z[z > 0]
        num_points[i] = int(len(z))
        if len(z) >= conf.min_points:
            ranges[i] = depth_range_from_depths(z, conf.depth_percentiles, conf.depth_margin)
            origin[i] = "own points"
        else:
            pending.append(i)
    for i in pending:
        neighbours = sources[i][:conf.num_src]
        neighbour_ids = np.unique(np.concatenate([splits[j] for j, _ in neighbours] or [np.zeros(0, np.int64)]))
        z = _in_image(scene, i, points[neighbour_ids])
        how = "neighbours' points"
        if len(z) < conf.min_points:
            z = _in_image(scene, i, points)
            how = "all points in view"
        if len(z) >= conf.min_points:
            ranges[i] = depth_range_from_depths(z, conf.depth_percentiles, conf.depth_margin)
            origin[i] = how
    for i in pending:
        if ranges[i] is None:
            known = np.array([r for r in ranges if r is not None])
            if len(known) == 0:
                raise WorkspaceError(f"no view observes {conf.min_points} sparse points in front of it, so no "
                                     "depth range can be computed", scene.root,
                                     "check the model (is it a valid reconstruction?) or lower --min-points")
            ranges[i] = (float(np.median(known[:, 0])), float(np.median(known[:, 1])))
            origin[i] = "median of other views"
    if pending:
        listing = ", ".join(f"{names[i]} ({num_points[i]} points: {origin[i]})" for i in pending[:10])
        report.warnings.append(f"{len(pending)} view(s) observe fewer than {conf.min_points} sparse points; "
                               f"their depth range comes from elsewhere: {listing}"
                               + (" ..." if len(pending) > 10 else ""))
    for i, v in enumerate(scene.views):
        v.depth_range = ranges[i]
    report.views = [_view_entry(v, names, num_points[i], origin[i], conf.num_src) for i, v in enumerate(scene.views)]
    return report


def _view_entry(v, names: list[str], num_points: int, origin: str, num_src: int) -> dict[str, Any]:
    near, far = v.depth_range
    return {"name": v.name, "near": float(near), "far": float(far), "num_points": int(num_points),
            "range_from": origin, "sources": [[names[j], round(float(s), 4)] for j, s in v.sources[:num_src]]}
