"""Scene preparation: depth ranges from sparse points and MVSNet view selection."""
from __future__ import annotations

import time

import numpy as np
import pytest

from mvsrecon.errors import InputError, WorkspaceError
from mvsrecon.scene.model import Scene, View
from mvsrecon.scene.prepare import (PrepareConfig, angle_score, depth_range_from_depths, observations,
                                    pair_scores, prepare_scene, rank_sources)

K = np.array([[100.0, 0, 49.5], [0, 100.0, 49.5], [0, 0, 1]])


def look_at(center, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    """World-to-camera pose of a camera at ``center`` looking at ``target`` (y roughly down)."""
    center = np.asarray(center, float)
    z = np.asarray(target, float) - center
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, -1.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ center
    return T


def ring_scene(angles_deg, radius=10.0, points=None, point_ids=None) -> Scene:
    """Cameras on a horizontal circle around the origin, at the given azimuths, all seeing every point."""
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.5, 0.5, (50, 3)) if points is None else points
    views = []
    for i, a in enumerate(angles_deg):
        c = radius * np.array([np.cos(np.radians(a)), np.sin(np.radians(a)), 0.0])
        ids = np.arange(len(pts)) if point_ids is None else point_ids[i]
        views.append(View(name=f"{i:02d}.png", image_path=f"{i:02d}.png", width=100, height=100, K=K,
                          T=look_at(c), point_ids=np.asarray(ids, np.int64)))
    return Scene(views=views, points=pts)


def brute_force_scores(scene: Scene, theta0=5.0, sigma1=1.0, sigma2=10.0) -> np.ndarray:
    """colmap2mvsnet's double loop: score[i, j] = sum over shared points of the angle score."""
    n = len(scene.views)
    score = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            shared = set(scene.views[i].point_ids.tolist()) & set(scene.views[j].point_ids.tolist())
            ci, cj = scene.views[i].center, scene.views[j].center
            for p in shared:
                x = scene.points[p]
                cos = np.dot(ci - x, cj - x) / np.linalg.norm(ci - x) / np.linalg.norm(cj - x)
                theta = np.degrees(np.arccos(np.clip(cos, -1, 1)))
                sigma = sigma1 if theta <= theta0 else sigma2
                score[i, j] += np.exp(-(theta - theta0) ** 2 / (2 * sigma ** 2))
            score[j, i] = score[i, j]
    return score


def test_angle_score_is_mvsnets_piecewise_gaussian():
    theta = np.array([5.0, 4.0, 6.0, 15.0, 0.0])
    expected = [1.0, np.exp(-0.5), np.exp(-1 / 200), np.exp(-100 / 200), np.exp(-25 / 2)]
    assert np.allclose(angle_score(theta), expected)


def test_view_selection_picks_expected_sources_in_order():
    # view 0 at azimuth 0; others at 5, 15, 40 and 1 degrees (seen from the origin); view 5 sees other points
    pts = np.concatenate([np.random.default_rng(1).uniform(-0.2, 0.2, (40, 3)),
                          np.random.default_rng(2).uniform(-0.2, 0.2, (10, 3)) + [0, 0, 3.0]])
    ids = [np.arange(40)] * 5 + [np.arange(40, 50)]
    scene = ring_scene([0, 5, 15, 40, 1, 180], points=pts, point_ids=ids)
    report = prepare_scene(scene, PrepareConfig(num_src=10, min_points=5))
    srcs = [j for j, _ in scene.views[0].sources]
    # ~5 deg: score ~1/point; 15: exp(-0.5); 40: exp(-6.1); 1 deg: exp(-8)
    assert srcs == [1, 2, 3, 4]
    scores = [s for _, s in scene.views[0].sources]
    assert scores == sorted(scores, reverse=True)
    assert scores[0] == pytest.approx(40 * 1.0, rel=0.02)
    assert scores[1] == pytest.approx(40 * np.exp(-0.5), rel=0.05)
    # view 5 shares no point with anyone: no sources, and it is nobody's source
    assert scene.views[5].sources == []
    assert all(5 not in [j for j, _ in v.sources] for v in scene.views[:5])
    assert any("share no sparse point" in w for w in report.warnings)
    # num_src cuts the report's list, not the view's full ranking
    report = prepare_scene(scene, PrepareConfig(num_src=2, min_points=5))
    assert [j for j, _ in scene.views[0].sources] == [1, 2, 3, 4]
    assert [name for name, _ in report.views[0]["sources"]] == ["01.png", "02.png"]


def test_vectorised_scores_match_the_brute_force_loop():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-1, 1, (120, 3))
    angles = rng.uniform(0, 360, 9)
    ids = [np.sort(rng.choice(120, size=rng.integers(20, 100), replace=False)) for _ in angles]
    scene = ring_scene(angles, points=pts, point_ids=ids)
    ref = brute_force_scores(scene)
    v, p = observations(scene)
    centers = np.array([x.center for x in scene.views])
    for chunk in (7, 2_000_000):  # tiny chunks exercise the chunk boundaries
        a, b, s = pair_scores(centers, pts, v, p, chunk=chunk)
        got = np.zeros_like(ref)
        got[a, b] = s
        got[b, a] = s
        assert np.allclose(got, ref)
    sources = rank_sources(len(angles), a, b, s)
    for i, src in enumerate(sources):
        expected = [j for j in np.argsort(-ref[i], kind="stable") if ref[i, j] > 0]
        assert [j for j, _ in src] == expected


def test_view_selection_scales_to_thousands_of_views():
    rng = np.random.default_rng(0)
    n_views, n_points, track = 2000, 100_000, 6
    centers = rng.normal(size=(n_views, 3)) * 10
    points = rng.normal(size=(n_points, 3))
    obs_point = np.repeat(np.arange(n_points), track)
    obs_view = rng.integers(0, n_views, n_points * track)
    key = np.unique(obs_point * n_views + obs_view)
    obs_view, obs_point = key % n_views, key // n_views
    start = time.perf_counter()
    a, b, s = pair_scores(centers, points, obs_view, obs_point)
    sources = rank_sources(n_views, a, b, s)
    seconds = time.perf_counter() - start
    assert len(sources) == n_views and sum(len(x) for x in sources) == 2 * len(s)
    assert seconds < 30, f"view selection took {seconds:.1f} s for ~1.5M point pairs"


def test_depth_range_numbers():
    z = np.linspace(4.0, 6.0, 1001)
    near, far = depth_range_from_depths(z, (1.0, 99.0), margin=0.25)
    lo, hi = 4.02, 5.98
    assert near == pytest.approx(lo - 0.25 * (hi - lo))
    assert far == pytest.approx(hi + 0.25 * (hi - lo))
    # a frontal plane: the spread floor (10 % of the far percentile) keeps the range open
    near, far = depth_range_from_depths(np.full(50, 5.0), (1.0, 99.0), margin=0.25)
    assert near == pytest.approx(5.0 - 0.125) and far == pytest.approx(5.0 + 0.125)
    # near never drops below half the low percentile, and outliers beyond the percentiles are ignored
    near, far = depth_range_from_depths(np.r_[np.linspace(1.0, 100.0, 1000), 1e6], margin=1.0)
    assert near >= 0.5 and far < 300


def test_depth_ranges_per_view_and_fallbacks():
    rng = np.random.default_rng(4)
    pts = rng.uniform(-0.5, 0.5, (200, 3))
    # view 2 observes only 3 points: its range comes from its neighbours' points
    ids = [np.arange(200), np.arange(200), np.arange(3), np.arange(200)]
    scene = ring_scene([0, 10, 20, 30], points=pts, point_ids=ids)
    report = prepare_scene(scene, PrepareConfig(min_points=20))
    entry = {v["name"]: v for v in report.views}
    assert entry["00.png"]["range_from"] == "own points"
    assert entry["02.png"]["range_from"] == "neighbours' points" and entry["02.png"]["num_points"] == 3
    assert any("02.png" in w and "fewer than 20" in w for w in report.warnings)
    for v in scene.views:
        z = pts @ v.T[2, :3] + v.T[2, 3]
        near, far = v.depth_range
        assert near < z.min() + 0.05 and far > z.max() - 0.05  # 1st-99th percentiles + 25 % margin
        assert far - near < 2 * (z.max() - z.min())


def test_depth_range_falls_back_to_all_points_then_median():
    pts = np.random.default_rng(5).uniform(-0.5, 0.5, (100, 3))
    ids = [np.arange(100), np.arange(100), np.zeros(0, np.int64)]
    scene = ring_scene([0, 10, 20], points=pts, point_ids=ids)
    report = prepare_scene(scene)
    assert report.views[2]["range_from"] == "all points in view"
    # a view that sees no point at all (looking away) gets the median of the others
    scene.views[2].T = look_at([20.0, 0, 0], [40.0, 0, 0])
    report = prepare_scene(scene)
    assert report.views[2]["range_from"] == "median of other views"
    assert scene.views[2].depth_range == pytest.approx(
        tuple(np.median([scene.views[0].depth_range, scene.views[1].depth_range], axis=0)))


def test_scene_without_points_keeps_its_ranges_or_fails_clearly():
    scene = ring_scene([0, 10], point_ids=[np.zeros(0, np.int64)] * 2)
    with pytest.raises(WorkspaceError, match="no sparse points"):
        prepare_scene(scene)
    for v in scene.views:
        v.depth_range = (1.0, 2.0)
    scene.views[0].sources = [(1, 3.0)] * 12
    report = prepare_scene(scene, PrepareConfig(num_src=10))
    assert len(scene.views[0].sources) == 12 and scene.views[1].depth_range == (1.0, 2.0)
    assert len(report.views[0]["sources"]) == 10
    assert "kept its own" in report.warnings[0]


def test_config_validation():
    with pytest.raises(InputError):
        PrepareConfig(num_src=0).validate()
    with pytest.raises(InputError):
        PrepareConfig(depth_percentiles=(99.0, 1.0)).validate()
    PrepareConfig(num_src=25).validate()  # more than 20 sources is allowed
