"""The plane-sweep depth estimator: box-filter NCC, best-k, and whole estimates on scenes with
exact ground truth (ray-cast textured planes here; the synthetic generator's scenes below)."""
from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import planesweep_scene as S
from mvsrecon.depth.base import DepthEstimator, ViewData
from mvsrecon.depth.ncc import box_mean, insert_best_k, ncc, reference_windows
from mvsrecon.depth.planesweep import (PlaneSweepConfig, PlaneSweepEstimator, _grey, _sweep_kernels, _sweep_torch,
                                       _winners_kernels, _winners_torch, overlap_and_parallax,
                                       tilted_plane_hypotheses)
from mvsrecon.depth.planesweep_kernels import run_tasks, split_work
from mvsrecon.errors import EstimationError, InputError
from mvsrecon.eval.ground_truth import camera_visibility
from mvsrecon.geometry.camera import backproject
from mvsrecon.geometry.warp import project_inverse_depths, resize_intrinsics, source_rays

FAST = {"coarse_hypotheses": (24, 48), "tilts_deg": (), "fine_hypotheses": 8}
"""A cheap configuration for tests that are not about the default's accuracy."""


def rel_error(depth: np.ndarray, gt: np.ndarray) -> np.ndarray:
    return np.abs(depth - gt) / np.maximum(gt, 1e-12)


# ----------------------------------------------------------------------------- NCC pieces


def test_box_mean_equals_a_direct_windowed_mean():
    x = torch.randn(2, 13, 17, dtype=torch.float64)
    for r in (1, 3):
        want = F.avg_pool2d(x.unsqueeze(1), 2 * r + 1, stride=1, padding=r, count_include_pad=False)[:, 0]
        assert torch.allclose(box_mean(x, r), want, atol=1e-10)


def test_ncc_is_one_for_affine_copies_and_minus_one_for_negatives():
    g = torch.Generator().manual_seed(0)
    ref = torch.rand(20, 24, generator=g) - 0.5
    win = reference_windows(ref, 2, 1e-3)
    warped = torch.stack([0.5 * ref + 0.2, -ref, torch.rand(20, 24, generator=g) - 0.5, torch.zeros(20, 24)])
    out = ncc(win, warped, 1e-3)  # 4,20,24
    assert torch.allclose(out[0], torch.ones(20, 24), atol=1e-4)
    assert torch.allclose(out[1], -torch.ones(20, 24), atol=1e-4)
    assert out[2].abs().mean() < 0.4  # unrelated texture
    assert torch.equal(out[3], torch.zeros(20, 24))  # a flat window carries no evidence
    flat = reference_windows(torch.zeros(20, 24), 2, 1e-3)
    assert torch.equal(ncc(flat, warped, 1e-3), torch.zeros(4, 20, 24))


def test_insert_best_k_keeps_the_k_largest_sorted():
    g = torch.Generator().manual_seed(1)
    values = torch.randn(7, 5, 6, generator=g)
    for k in (1, 2, 3):
        best = torch.full((k, 5, 6), -9.0)
        for v in values:
            insert_best_k(best, v)
        assert torch.equal(best, values.topk(k, dim=0).values)


def test_tilted_plane_hypotheses_lie_on_planes():
    K = torch.tensor([[100.0, 0, 49.5], [0, 100.0, 39.5], [0, 0, 1]])
    q = tilted_plane_hypotheses(K, 30.0, 5, (100, 80), 0.1, 0.5)  # 5,80,100
    n = torch.tensor([0.0, math.sin(math.radians(30)), math.cos(math.radians(30))])
    y, x = torch.meshgrid(torch.arange(80.0), torch.arange(100.0), indexing="ij")
    rays = torch.stack([(x - 49.5) / 100, (y - 39.5) / 100, torch.ones_like(x)])  # 3,80,100
    for j in range(5):
        X = rays / q[j]  # points at those inverse depths
        offset = (n.reshape(3, 1, 1) * X).sum(0)
        assert torch.allclose(offset, offset.mean().expand_as(offset), rtol=1e-4)  # one plane
    flat = tilted_plane_hypotheses(K, 0.0, 5, (100, 80), 0.1, 0.5)
    assert torch.allclose(flat, torch.linspace(0.1, 0.5, 5).reshape(5, 1, 1).expand(5, 80, 100))


# ----------------------------------------------------------------------------- scenes


@pytest.fixture(scope="module")
def planes():
    """Reference + 4 sources of a slanted wall with a box in front (320 x 240)."""
    views, depths = S.make_views(320, 240, 5, seed=0)
    return views, depths


def test_is_a_depth_estimator():
    est = PlaneSweepEstimator()
    assert isinstance(est, DepthEstimator)
    assert est.name == "planesweep"
    s = est.settings()
    json.dumps(s)
    assert s["estimator"] == "planesweep" and "version" in s and "chunk_pixels" not in s
    assert PlaneSweepEstimator(band=3.0).settings() != s
    assert PlaneSweepEstimator(chunk_pixels=1000).settings() == s
    assert PlaneSweepEstimator(backend="torch").settings() == s and "backend" not in s
    # propagation's settings are in the hash only when it runs (the default's hash stays as it was)
    assert PlaneSweepEstimator(refine_iterations=0, refine_radii=(5,)).settings() == s
    on = PlaneSweepEstimator(refine_iterations=1).settings()
    assert on != s and tuple(on["refine_radii"]) == (3, 9)


def test_bad_settings_are_input_errors():
    with pytest.raises(InputError):
        PlaneSweepEstimator(top_k=(0, 2))
    with pytest.raises(InputError):
        PlaneSweepEstimator(coarse_hypotheses=(64, 8))
    with pytest.raises(TypeError):
        PlaneSweepEstimator(no_such_option=1)
    with pytest.raises(InputError, match="backend"):
        PlaneSweepEstimator(backend="cuda")
    for bad in ({"refine_iterations": -1}, {"refine_radii": ()}, {"refine_radii": (0,)}, {"refine_margin": -0.1}):
        with pytest.raises(InputError, match="propagation"):
            PlaneSweepEstimator(**bad)


def test_scales_adapt_to_the_image_size():
    conf = PlaneSweepConfig()
    assert conf.scales(320, 240) == [2, 1]
    assert conf.scales(318, 238) == [2, 1]  # undistorted images lose a pixel or two
    assert conf.scales(640, 480) == [4, 2, 1]
    assert conf.scales(1600, 1200) == [8, 4, 2, 1]
    assert conf.scales(1000, 1000) == [4, 2, 1]
    assert conf.scales(4000, 3000) == [8, 4, 2, 1]
    assert conf.scales(200, 150) == [1]


def test_finer_bands_follow_the_neighbours_across_a_depth_edge():
    """A pixel's own band, and with neighbour_radius the bands around the farthest and the nearest
    previous estimate within that radius: beside an edge both sides' surfaces are searched."""
    from mvsrecon.depth.planesweep import _Stage

    q = torch.full((4, 4), 0.5)
    q[:, 2:] = 0.25  # a depth edge between columns 1 and 2 (inverse depths)
    step = torch.full((4, 4), 0.01)
    prev = _Stage(q=q, score=q, mass=q, n_valid=q, step=step)
    own = PlaneSweepEstimator._bands(prev, 2.0, 5, 0, (4, 4), 0.1, 1.0)  # 5,H,W
    assert own.shape == (5, 4, 4) and torch.allclose(own[2], q) and torch.allclose(own[4] - own[0], 2 * 2 * step)
    bands = PlaneSweepEstimator._bands(prev, 2.0, 5, 1, (4, 4), 0.1, 1.0)  # 15,H,W: own, farthest, nearest
    centre = bands[2::5]  # 3,H,W
    assert torch.allclose(bands[:5], own)
    col = lambda v: torch.full((4,), v)  # noqa: E731
    assert torch.allclose(centre[1, :, 1], col(0.25)) and torch.allclose(centre[2, :, 2], col(0.5))  # beside the edge
    assert torch.allclose(centre[1, :, 0], col(0.5)) and torch.allclose(centre[2, :, 3], col(0.25))  # away from it


def test_neighbour_bands_recover_the_surfaces_beside_depth_edges(planes):
    views, depths = planes
    gt = depths[0]
    wrong = {}
    for radius in (0, 1):
        res = PlaneSweepEstimator(neighbour_radius=radius).estimate(views[0], views[1:], S.loose_range(gt))
        wrong[radius] = ((rel_error(res.depth, gt) >= 0.01) & (gt > 0)).sum()
    assert wrong[1] < 0.75 * wrong[0]  # measured 769 against 1362 pixels off by 1 % or more (of 76,800)


def test_propagation_hypotheses_extrapolate_the_neighbours_planes():
    """On a plane (inverse depth affine in the pixel coordinates) every neighbour's plane,
    extrapolated, is the pixel's own; beside a depth edge the neighbour across it brings the
    other side's plane (one-sided gradients: the difference across the edge is left out)."""
    from mvsrecon.depth.planesweep import propagation_hypotheses

    y, x = torch.meshgrid(torch.arange(12.0), torch.arange(16.0), indexing="ij")
    plane = 0.3 + 0.004 * x - 0.002 * y
    hyp = propagation_hypotheses(plane, (2, 5), 0.1, 1.0)
    assert hyp.shape == (9, 12, 16) and torch.equal(hyp[0], plane)
    assert torch.allclose(hyp, plane.expand(9, 12, 16), atol=1e-6)
    back = 0.2 + 0.001 * x  # a slanted background on the right of column 8
    edge = torch.where(x < 8, plane, back)
    hyp = propagation_hypotheses(edge, (3,), 0.1, 1.0)  # own, left, right, up, down
    assert torch.allclose(hyp[2][:, 5:8], back[:, 5:8], atol=1e-6)  # the right neighbour's plane, beyond the edge
    assert torch.allclose(hyp[1][:, 8:11], plane[:, 8:11], atol=1e-6)  # the left neighbour's
    assert torch.allclose(hyp[3][3:], edge[3:], atol=1e-6)  # along the edge nothing changes
    assert float(propagation_hypotheses(edge * 10, (3,), 0.1, 1.0).max()) <= 1.0  # kept in the range


def test_propagation_recovers_the_wall_beside_occluding_boxes():
    """Two boxes well in front of a finely textured wall: the coarse stage's wide windows fatten
    the boxes onto the wall beside them, and the finer stages' bands do not reach far enough to
    undo all of it. A propagation pass (``refine_iterations``) takes the wall's plane from the
    pixels beyond the halo. Measured (320x240, 6 views), right and confident on the wall within
    12 px of the boxes: 0.910 without, 0.925 with; wrong and confident 0.058 / 0.053; over the
    whole view 0.9905 / 0.9917."""
    ex, ey = np.eye(3)[0], np.eye(3)[1]
    patches = [S.Patch(np.array([0.0, 0.0, 6.0]), ex, ey, (6.0, 6.0), 1, cell=0.015),
               S.Patch(np.array([0.2, -0.1, 3.5]), ex, ey, (0.45, 0.35), 3, cell=0.02),
               S.Patch(np.array([-0.9, 0.5, 4.5]), ex, ey, (0.3, 0.5), 5, cell=0.02)]
    views, depths = S.make_views(320, 240, 6, seed=0, patches=patches)
    gt = depths[0]
    box = gt < 5.0
    near = torch.nn.functional.max_pool2d(torch.from_numpy(box.astype(np.float32))[None, None], 25, 1, 12)[0, 0]
    near = (near.numpy() > 0) & ~box  # the wall within 12 px of a box
    right, wrong, info = {}, {}, {}
    for n in (0, 1):
        res = PlaneSweepEstimator(refine_iterations=n).estimate(views[0], views[1:], S.loose_range(gt))
        err, conf = rel_error(res.depth, gt), res.confidence >= 0.5
        right[n] = (conf & (err < 0.01))[near].mean(), (conf & (err < 0.01)).mean()
        wrong[n] = (conf & (err >= 0.01))[near].mean()
        info[n] = res.info["stages"]
    assert len(info[1]) == len(info[0]) + 1 and info[1][-1]["propagation"] and 0 < info[1][-1]["taken"] < 0.1
    assert right[1][0] >= right[0][0] + 0.01  # beside the boxes
    assert wrong[1] < wrong[0] and right[1][1] >= right[0][1]  # and nowhere worse


def test_plane_scene_accuracy_and_outputs(planes):
    views, depths = planes
    gt = depths[0]
    res = PlaneSweepEstimator().estimate(views[0], views[1:], S.loose_range(gt))
    for a in (res.depth, res.confidence, res.normal):
        assert a.dtype == np.float32 and np.isfinite(a).all()
    assert res.depth.shape == gt.shape and res.normal.shape == gt.shape + (3,)
    assert ((res.confidence >= 0) & (res.confidence <= 1)).all()
    assert (res.confidence[res.depth == 0] == 0).all()
    keep = (res.confidence >= 0.5) & (gt > 0)
    rel = rel_error(res.depth, gt)
    assert keep.sum() / (gt > 0).sum() > 0.95
    assert np.median(rel[keep]) < 0.0015  # measured 0.106 % (0.05 % with 7x7 windows, version 2)
    assert (rel[keep] < 0.01).mean() > 0.97
    # normals: unit where valid, facing the camera, and the wall's where the wall is
    norm = np.linalg.norm(res.normal, axis=-1)
    ok = res.depth > 0
    assert np.allclose(norm[ok & (norm > 0)], 1.0, atol=1e-4)
    T = views[0].T
    wall_n = -(T[:3, :3] @ np.cross(S.default_patches(0)[0].u, S.default_patches(0)[0].v))
    wall = ok & (gt > 5.2)
    assert np.median(res.normal[wall] @ wall_n) > 0.98
    assert res.info["sources_used"] == [v.name for v in views[1:]]
    assert res.info["sources_skipped"] == []


def test_chunking_does_not_change_the_result(planes):
    views, depths = planes
    rng = S.loose_range(depths[0])
    a = PlaneSweepEstimator(**FAST, backend="torch").estimate(views[0], views[1:3], rng)
    b = PlaneSweepEstimator(**FAST, backend="torch", chunk_pixels=5000).estimate(views[0], views[1:3], rng)
    assert np.array_equal(a.depth, b.depth) and np.array_equal(a.confidence, b.confidence)


class CountingSources:
    """A lazy source sequence that counts accesses (the pipeline's loads images on access)."""

    def __init__(self, views):
        self.views = views
        self.count = [0] * len(views)

    def __len__(self):
        return len(self.views)

    def __getitem__(self, i):
        self.count[i] += 1
        return self.views[i]


def test_sources_are_streamed(planes):
    views, depths = planes
    seq = CountingSources(views[1:])
    res = PlaneSweepEstimator(**FAST).estimate(views[0], seq, S.loose_range(depths[0]))
    stages = len(res.info["stages"])
    assert seq.count == [stages + 1] * 4  # once to check it, once per stage


def test_occluded_source_does_not_spoil_the_surface():
    """A slab right in front of one source hides half of the wall from it (and only from it)."""
    ex, ey, ez = np.eye(3)
    wall = [S.Patch(np.array([0.0, 0.0, 5.0]), np.cos(0.25) * ex + np.sin(0.25) * ez, ey, (6.0, 6.0), 1)]
    centres = S.camera_centres(5, 0.6)
    slab = S.Patch(centres[1] + np.array([0.1, 0.0, 0.5]), ex, ey, (0.15, 0.3), 1)  # same texture as the wall
    K = S.intrinsics(320, 240)
    target = np.array([0.0, 0.0, 5.0])
    views, gts = [], []
    for i, c in enumerate(centres):
        T = S.look_at(c, target)
        img, d = S.render(wall + [slab], K, T, 320, 240)
        views.append(ViewData(image=img, K=K.copy(), T=T, name=f"v{i}"))
        gts.append(d)
    gt = gts[0]
    # reference pixels whose wall point source 1 does not see
    a, b = source_rays(torch.tensor(K), torch.tensor(K), torch.tensor(views[1].T @ np.linalg.inv(views[0].T)), 240, 320)
    q = torch.from_numpy(1.0 / gt.astype(np.float64))[None]
    xy, _ = project_inverse_depths(a, b, q)
    z = ((a[2] + b[2] * q) / q)[0].numpy()
    xi = xy[0, ..., 0].round().long().clamp(0, 319).numpy()
    yi = xy[0, ..., 1].round().long().clamp(0, 239).numpy()
    hidden = gts[1][yi, xi] < 0.95 * z
    assert 0.3 < hidden.mean() < 0.7 and gt.min() > 4.0  # the slab is not in the reference
    rng = S.loose_range(gt)
    best_k = PlaneSweepEstimator(**FAST).estimate(views[0], views[1:], rng)
    mean_all = PlaneSweepEstimator(**FAST, top_k=(4, 4)).estimate(views[0], views[1:], rng)
    ok_k = (rel_error(best_k.depth, gt)[hidden] < 0.01).mean()
    ok_all = (rel_error(mean_all.depth, gt)[hidden] < 0.01).mean()
    assert ok_k > 0.98  # measured 1.000
    assert np.median(rel_error(best_k.depth, gt)[hidden]) < 0.001  # measured 0.059 %
    assert ok_k > ok_all + 0.01  # averaging every source does worse there (measured 0.975)


def test_a_surface_only_one_source_sees_is_found_and_trusted():
    """Small slabs just in front of three of four sources hide the middle of the wall from them:
    there the reference and one source alone see it. The mean of the best two scores averages in
    an occluded source and halves the winner's score, so the depth comes out right but
    unconfident; the best source alone (the default ``top_k`` at the finer stages) carries it."""
    ex, ey, ez = np.eye(3)
    P = np.array([0.0, 0.0, 5.0])
    wall = [S.Patch(P, np.cos(0.25) * ex + np.sin(0.25) * ez, ey, (6.0, 6.0), 1)]
    centres = S.camera_centres(5, 0.6)
    slabs = [S.Patch(c + 0.15 * (P - c) / np.linalg.norm(P - c), ex, ey, (0.035, 0.035), 7) for c in centres[2:]]
    K = S.intrinsics(320, 240)
    views, gts = [], []
    for i, c in enumerate(centres):
        T = S.look_at(c, P)
        img, d = S.render(wall + slabs, K, T, 320, 240)
        views.append(ViewData(image=img, K=K.copy(), T=T, name=f"v{i}"))
        gts.append(d)
    gt = gts[0]
    assert gt.min() > 4.0  # no slab in the reference
    y, x = torch.meshgrid(torch.arange(240.0), torch.arange(320.0), indexing="ij")
    points = backproject(x, y, torch.from_numpy(gt).double(), torch.tensor(K), torch.tensor(views[0].T)).reshape(-1, 3)
    seen_by = sum(camera_visibility(points.numpy(), {"K": K, "T": views[j].T, "width": 320, "height": 240}, gts[j])[0]
                  for j in range(1, 5)).reshape(gt.shape)  # sources that see each reference pixel's wall point
    lone = seen_by == 1
    assert 0.15 < lone.mean() < 0.3  # measured 0.223
    rng = S.loose_range(gt)
    assert PlaneSweepConfig().top_k == (1, 1)
    for top_k, ok_min, trusted in (((1, 1), 0.99, (0.9, 1.0)), ((1, 2), 0.95, (0.0, 0.3))):
        r = PlaneSweepEstimator(**FAST, top_k=top_k).estimate(views[0], views[1:], rng)
        assert (rel_error(r.depth, gt)[lone] < 0.01).mean() > ok_min  # measured 1.000 / 0.981
        lo, hi = trusted
        assert lo <= (r.confidence[lone] >= 0.5).mean() <= hi  # measured 1.000 / 0.040


def test_bad_depth_ranges_are_estimation_errors(planes):
    views, _ = planes
    est = PlaneSweepEstimator(**FAST)
    for rng in [(5.0, 5.0), (6.0, 2.0), (0.0, 4.0), (-1.0, 4.0), (1.0, float("inf")), (float("nan"), 3.0), (1.0,)]:
        with pytest.raises(EstimationError):
            est.estimate(views[0], views[1:], rng)


def test_unusable_sources_are_skipped_and_recorded(planes):
    views, depths = planes
    away = ViewData(image=views[1].image, K=views[1].K, T=S.look_at(np.zeros(3), np.array([0.0, 0.0, -5.0])),
                    name="looks-away")
    same = ViewData(image=views[0].image, K=views[0].K, T=views[0].T, name="no-baseline")
    nan_k = ViewData(image=views[2].image, K=np.full((3, 3), np.nan), T=views[2].T, name="nan-K")
    srcs = [away, views[1], same, nan_k, views[2]]
    res = PlaneSweepEstimator(**FAST).estimate(views[0], srcs, S.loose_range(depths[0]))
    assert res.info["sources_used"] == [views[1].name, views[2].name]
    reasons = {s["name"]: s["reason"] for s in res.info["sources_skipped"]}
    assert set(reasons) == {"looks-away", "no-baseline", "nan-K"}
    assert "overlap" in reasons["looks-away"] and "baseline" in reasons["no-baseline"]
    assert np.median(rel_error(res.depth, depths[0])[depths[0] > 0]) < 0.005
    with pytest.raises(EstimationError, match="none of its 2 source views"):
        PlaneSweepEstimator(**FAST).estimate(views[0], [away, same], S.loose_range(depths[0]))
    with pytest.raises(EstimationError):
        PlaneSweepEstimator(**FAST).estimate(views[0], [], S.loose_range(depths[0]))


def test_bad_reference_is_an_estimation_error(planes):
    views, depths = planes
    rng = S.loose_range(depths[0])
    bad_k = ViewData(image=views[0].image, K=np.zeros((3, 3)), T=views[0].T, name="zero-K")
    bad_img = ViewData(image=np.zeros((10,), np.uint8), K=views[0].K, T=views[0].T, name="1-D")
    for ref in (bad_k, bad_img):
        with pytest.raises(EstimationError):
            PlaneSweepEstimator(**FAST).estimate(ref, views[1:], rng)


def test_sources_of_another_size(planes):
    """A half-size source with its own (scaled) K works as well as the full-size one."""
    views, depths = planes
    big = views[1]
    small_img = big.image.reshape(120, 2, 160, 2, 3).mean(axis=(1, 3)).astype(np.uint8)
    K = big.K.copy()
    K[:2] *= 0.5
    K[:2, 2] -= 0.25  # (x + 0.5) / 2 - 0.5
    small = ViewData(image=small_img, K=K, T=big.T, name="small")
    res = PlaneSweepEstimator(**FAST).estimate(views[0], [small, views[2]], S.loose_range(depths[0]))
    assert res.info["sources_used"] == ["small", views[2].name]
    rel = rel_error(res.depth, depths[0])
    assert np.median(rel[depths[0] > 0]) < 0.003


def test_textureless_reference_gives_no_depth_and_no_nans(planes):
    views, depths = planes
    flat = ViewData(image=np.full_like(views[0].image, 128), K=views[0].K, T=views[0].T, name="flat")
    res = PlaneSweepEstimator(**FAST).estimate(flat, views[1:3], S.loose_range(depths[0]))
    assert (res.depth == 0).all() and (res.confidence == 0).all()
    assert np.isfinite(res.normal).all() and (res.normal == 0).all()


def test_overlap_and_parallax_by_hand():
    K = np.array([[100.0, 0, 49.5], [0, 100.0, 39.5], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = -0.5  # source 0.5 to the right
    overlap, parallax = overlap_and_parallax(K, K, T, (100, 80), (100, 80), 0.1, 0.5)
    assert 0.5 < overlap < 1.0
    assert parallax == pytest.approx(100 * 0.5 * 0.4, rel=1e-6)  # f * baseline * (q_hi - q_lo)
    assert overlap_and_parallax(K, K, np.eye(4), (100, 80), (100, 80), 0.1, 0.5)[1] == 0.0


# ----------------------------------------------------------------------------- the two backends


@pytest.fixture(scope="module")
def sweep_case():
    """A 64 x 48 reference, two sources (one of another size) and per-pixel hypotheses around
    the true inverse depth, some outside the range and some behind a source."""
    views, depths = S.make_views(64, 48, 3, seed=2)
    ref = _grey(views[0].image, "ref")
    K = torch.from_numpy(views[0].K)
    srcs = []
    for v, size in ((views[1], (64, 48)), (views[2], (40, 30))):
        grey = F.interpolate(_grey(v.image, "src")[None, None], size=size[::-1], mode="bilinear",
                             align_corners=False, antialias=True)[0, 0]
        K_s = resize_intrinsics(torch.from_numpy(v.K), (64, 48), size)
        srcs.append((grey, K_s, torch.from_numpy(v.T @ np.linalg.inv(views[0].T))))
    q_true = torch.from_numpy(1.0 / depths[0]).float()  # H,W
    t = torch.linspace(-0.3, 0.3, 12).reshape(12, 1, 1)
    hyp = q_true * (1 + t)  # 12,H,W: two families of 6
    hyp[3, :5] = -1.0  # rays that miss a tilted family
    hyp[8, -4:] = -0.3  # behind the cameras
    rng = (float(q_true.min()) * 0.9, float(q_true.max()) * 1.1)
    return ref, K, srcs, hyp, rng


def _sweep(backend, case, k, threads=1, in_range=True):
    ref, K, srcs, hyp, rng = case
    refw = reference_windows(ref, 3, 0.01)
    best = torch.full((k,) + tuple(hyp.shape), 0.0)
    seen = torch.zeros(hyp.shape, dtype=torch.uint8)
    lo, hi = rng
    for grey, K_s, T_rel in srcs:
        if backend == "kernels":
            _sweep_kernels(grey, K, K_s, T_rel, hyp, (lo, hi) if in_range else None, refw, 0.01, threads, best, seen)
        else:
            limits = (hyp >= lo) & (hyp <= hi) if in_range else None
            _sweep_torch(grey, K, K_s, T_rel, hyp, limits, refw, 0.01, 1000, best, seen)
    return best, seen


@pytest.mark.parametrize("k", [1, 2])
def test_kernel_sweep_matches_torch(sweep_case, k):
    """Warp, windowed NCC and best-k of the kernel and of the tensor path agree to float32 round-off."""
    best_t, seen_t = _sweep("torch", sweep_case, k)
    best_k, seen_k = _sweep("kernels", sweep_case, k)
    assert 0.3 < (seen_t == 2).float().mean() < 0.95 and (seen_t == 0).any()  # valid and invalid samples
    assert (seen_k != seen_t).float().mean() < 1e-3  # only where a sample lands on a source's border (measured 0)
    same = (seen_k == seen_t).expand_as(best_t)
    assert (best_t[same] != 0).float().mean() > 0.3
    assert (best_k[same] - best_t[same]).abs().max() < 2e-5  # measured 5.6e-6
    assert torch.equal(best_k, best_k.sort(dim=0, descending=True).values)
    # per pixel and hypothesis the blocks are independent: the thread count changes nothing
    assert all(torch.equal(a, b) for a, b in zip(_sweep("kernels", sweep_case, k, threads=3), (best_k, seen_k)))
    # without a range, the out-of-range hypotheses count where they land inside a source
    assert (_sweep("kernels", sweep_case, k, in_range=False)[1] > seen_k).any()


@pytest.mark.parametrize("mode", [0, 1, 2])
@pytest.mark.parametrize("families", [1, 2])
def test_kernel_winners_match_torch(sweep_case, mode, families):
    best, seen = _sweep("torch", sweep_case, 2)
    hyp = sweep_case[3]
    a = _winners_torch(best.mean(0), seen, hyp, families, mode, 2, 0.05)
    b = _winners_kernels(best.clone(), seen, hyp, families, mode, 2, 0.05, 2)
    rel = (a.q - b.q).abs() / a.q.abs()
    assert rel.max() < (1e-5 if mode == 1 else 1e-6)  # the box filter's sums round differently
    assert (a.score - b.score).abs().max() < (1e-5 if mode == 1 else 1e-7)
    assert (a.mass - b.mass).abs().max() < 1e-4
    assert torch.equal(a.n_valid, b.n_valid)
    assert torch.allclose(a.step, b.step, rtol=1e-6, atol=0)


@pytest.mark.parametrize("radius", [1, 3])
@pytest.mark.parametrize("width", [1, 2, 5, 23])
def test_kernel_max_filter_matches_max_pool(radius, width):
    """The shiftable windows' maximum (r passes of a 3-wide maximum, out of place) equals
    max_pool2d's, bit for bit, also on images narrower than the window."""
    g = torch.Generator().manual_seed(width)
    best = torch.rand(1, 3, 9, width, generator=g)
    want = F.max_pool2d(best[0].unsqueeze(0), 2 * radius + 1, stride=1, padding=radius)[0]
    out = np.empty((3, 9, width), np.float32)
    from mvsrecon.depth.planesweep_kernels import filter_scores

    filter_scores(best.numpy(), 0, 3, 2, radius, out)
    assert torch.equal(torch.from_numpy(out), want)


def test_kernel_exp_is_accurate_where_the_soft_max_needs_it():
    """The vectorisable e^x of the winners' soft-max: relative error < 5e-6 on [-87, 0]
    (measured 3.9e-6), 1 at 0, and no overflow or NaN below the clamp."""
    from numba import njit

    from mvsrecon.depth.planesweep_kernels import _exp_neg

    @njit
    def ev(x, out):
        for i in range(x.shape[0]):
            out[i] = _exp_neg(x[i])

    x = -np.linspace(0.0, 87.0, 200001).astype(np.float32)
    out = np.empty_like(x)
    ev(x, out)
    assert np.abs(out / np.exp(x.astype(np.float64)) - 1).max() < 5e-6 and out[0] == 1.0
    far = np.array([-100.0, -1e30, -np.inf], np.float32)
    out = np.empty_like(far)
    ev(far, out)
    assert np.isfinite(out).all() and (out >= 0).all() and out.max() < 2e-38


def test_kernel_helpers_equal_the_tensor_operations():
    """The work between the sweeps on kernels: plane families, finer bands and grey images are the
    torch path's values exactly."""
    from mvsrecon.depth.planesweep import _Stage

    K = torch.tensor([[90.0, 0, 40], [0, 90, 30], [0, 0, 1]], dtype=torch.float64)
    for tilt in (0.0, 80.0, -30.0):
        a = tilted_plane_hypotheses(K, tilt, 7, (80, 60), 0.1, 0.9)
        assert torch.equal(tilted_plane_hypotheses(K, tilt, 7, (80, 60), 0.1, 0.9, threads=2), a)
    assert (tilted_plane_hypotheses(K, 80.0, 7, (80, 60), 0.1, 0.9) == -1).any()  # rays that miss the planes
    g = torch.Generator().manual_seed(3)
    q = 0.2 + 0.5 * torch.rand(15, 20, generator=g)
    prev = _Stage(q=q, score=q, mass=q, n_valid=q, step=0.02 * torch.rand(15, 20, generator=g))
    for radius in (0, 2):
        a = PlaneSweepEstimator._bands(prev, 2.0, 8, radius, (40, 30), 0.2, 0.7)
        assert torch.equal(PlaneSweepEstimator._bands(prev, 2.0, 8, radius, (40, 30), 0.2, 0.7, threads=2), a)
    for channels in (3, 4):
        img = np.random.default_rng(channels).integers(0, 256, (21, 33, channels), dtype=np.uint8)
        assert torch.allclose(_grey(img, "x", threads=2), _grey(img, "x"), rtol=0, atol=1e-7)


def test_backends_agree_on_a_scene(planes):
    """The whole estimate (two stages, two plane families) of both backends: the same depth to
    float round-off (a near tie at the first stage may go the other way at a few pixels; measured:
    none, the largest difference 1.3e-5 relative, in the confidence 5e-4)."""
    views, depths = planes
    rng = S.loose_range(depths[0])
    conf = {"coarse_hypotheses": (24, 48), "fine_hypotheses": 8}
    a = PlaneSweepEstimator(**conf, backend="kernels").estimate(views[0], views[1:], rng)
    b = PlaneSweepEstimator(**conf, backend="torch").estimate(views[0], views[1:], rng)
    assert [s["hypotheses"] for s in a.info["stages"]] == [s["hypotheses"] for s in b.info["stages"]]
    assert len(a.info["stages"]) == 2 and a.info["stages"][0]["families"] == 2
    valid = (a.depth > 0) & (b.depth > 0)
    assert valid.mean() > 0.9 and ((a.depth > 0) == (b.depth > 0)).mean() > 0.999
    rel = np.abs(a.depth - b.depth)[valid] / b.depth[valid]
    assert (rel > 1e-5).mean() < 2e-3  # measured 1.1e-3 (5x5 windows: more near ties)
    assert (np.abs(a.confidence - b.confidence) > 1e-3).mean() < 1e-3


def test_the_estimate_leaves_torch_threads_as_it_found_them(planes):
    views, depths = planes
    before = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        PlaneSweepEstimator(**FAST).estimate(views[0], views[1:3], S.loose_range(depths[0]))
        assert torch.get_num_threads() == 3
        with pytest.raises(EstimationError):
            PlaneSweepEstimator(**FAST).estimate(views[0], [], S.loose_range(depths[0]))
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)


def test_run_tasks_takes_every_task_once_and_raises():
    done = []
    run_tasks(lambda i: done.append(i), [(i,) for i in range(50)], threads=3)
    assert sorted(done) == list(range(50))

    def fail(i):
        if i == 7:
            raise ValueError("task 7")

    with pytest.raises(ValueError, match="task 7"):
        run_tasks(fail, [(i,) for i in range(20)], threads=2)


def test_a_slow_thread_delays_only_its_own_tasks():
    """On a shared machine one of the threads may get less of a core: the others take on the
    tasks it has not started (a static split would leave half of them to it)."""
    slow, count = [], {}

    def task(i):
        me = threading.get_ident()
        if not slow:
            slow.append(me)
        count[me] = count.get(me, 0) + 1
        time.sleep(0.1 if me == slow[0] else 0.005)

    t0 = time.perf_counter()
    run_tasks(task, [(i,) for i in range(24)], threads=2)
    assert sum(count.values()) == 24 and count[slow[0]] <= 4
    assert time.perf_counter() - t0 < 0.6  # a static split: 12 x 0.1 s
    blocks = split_work(16, 100, 2, 3)
    assert sorted((d, y0) for d0, d1, y0, y1 in blocks for d in range(d0, d1)) == [(d, 0) for d in range(16)]
    bands = split_work(4, 100, 4, 3)  # few hypotheses: bands of rows, each tall enough
    assert len(bands) > 4 and all(d1 == d0 + 1 and y1 - y0 >= 24 for d0, d1, y0, y1 in bands)
    covered = sorted((d0, y) for d0, _, y0, y1 in bands for y in range(y0, y1))
    assert covered == [(d, y) for d in range(4) for y in range(100)]


# ----------------------------------------------------------------------------- rendered scenes


def _synthetic_case(tmp_path_factory, seed: int):
    """The generator's 'objects' scene (320 x 240, 6 views), prepared as the pipeline does."""
    synthetic = pytest.importorskip("mvsrecon.synthetic")
    from mvsrecon.io import read_image, read_pfm
    from mvsrecon.scene.io import load_scene
    from mvsrecon.scene.prepare import prepare_scene

    out = tmp_path_factory.mktemp(f"objects{seed}")
    synthetic.run_synthetic(synthetic.SyntheticConfig(seed=seed, views=6, width=320, height=240), out)
    scene = load_scene(out / "sparse", out / "images")
    prepare_scene(scene)
    views = [ViewData(image=read_image(v.image_path), K=v.K, T=v.T, name=v.name) for v in scene.views]
    ref = 2
    v = scene.views[ref]
    gt = read_pfm(out / "gt" / "depth" / f"{v.name}.pfm")
    return views[ref], [views[i] for i, _ in v.sources], v.depth_range, gt


@pytest.mark.parametrize("seed", [0, 1])
def test_accuracy_on_rendered_objects(tmp_path_factory, seed):
    """conf >= 0.5 keeps >= 70 % of the ground-truth pixels at a median error below 0.5 % (the
    bar); asserted a little below what was measured (seed 0 / 1): coverage 0.850 / 0.942, median
    error of the kept pixels 0.276 % / 0.278 % (of all pixels: 0.360 % / 0.302 %; learned peers
    reach 0.15-0.37 % on such scenes before filtering), kept pixels within 1 %: 0.844 / 0.875.
    With 7x7 windows and the best two sources (version 2) the median was 0.198 %: the 5x5 windows
    of version 4 trade depth precision for completeness (bench/README.md)."""
    ref, sources, depth_range, gt = _synthetic_case(tmp_path_factory, seed)
    res = PlaneSweepEstimator().estimate(ref, sources, depth_range)
    valid = gt > 0
    keep = valid & (res.confidence >= 0.5)
    rel = rel_error(res.depth, gt)
    assert keep.sum() / valid.sum() >= 0.82
    assert np.median(rel[keep]) < 0.0032
    assert (rel[keep] < 0.01).mean() > 0.82  # the kept pixels are mostly right to 1 %
    assert np.isfinite(res.depth).all() and np.isfinite(res.confidence).all()
