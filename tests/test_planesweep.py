"""The plane-sweep depth estimator: box-filter NCC, best-k, and whole estimates on scenes with
exact ground truth (ray-cast textured planes here; the synthetic generator's scenes below)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import planesweep_scene as S
from mvsrecon.depth.base import DepthEstimator, ViewData
from mvsrecon.depth.ncc import box_mean, insert_best_k, ncc, reference_windows
from mvsrecon.depth.planesweep import (PlaneSweepConfig, PlaneSweepEstimator, overlap_and_parallax,
                                       tilted_plane_hypotheses)
from mvsrecon.errors import EstimationError, InputError
from mvsrecon.geometry.warp import project_inverse_depths, source_rays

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


def test_bad_settings_are_input_errors():
    with pytest.raises(InputError):
        PlaneSweepEstimator(top_k=(0, 2))
    with pytest.raises(InputError):
        PlaneSweepEstimator(coarse_hypotheses=(64, 8))
    with pytest.raises(TypeError):
        PlaneSweepEstimator(no_such_option=1)


def test_scales_adapt_to_the_image_size():
    conf = PlaneSweepConfig()
    assert conf.scales(320, 240) == [2, 1]
    assert conf.scales(318, 238) == [2, 1]  # undistorted images lose a pixel or two
    assert conf.scales(640, 480) == [4, 2, 1]
    assert conf.scales(1600, 1200) == [8, 4, 2, 1]
    assert conf.scales(1000, 1000) == [4, 2, 1]
    assert conf.scales(4000, 3000) == [8, 4, 2, 1]
    assert conf.scales(200, 150) == [1]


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
    assert np.median(rel[keep]) < 0.001  # measured 0.05 %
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
    a = PlaneSweepEstimator(**FAST).estimate(views[0], views[1:3], rng)
    b = PlaneSweepEstimator(**FAST, chunk_pixels=5000).estimate(views[0], views[1:3], rng)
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
    bar); asserted a little below what was measured (seed 0 / 1): coverage 0.78 / 0.90, median
    error of the kept pixels 0.157 % / 0.159 % (of all pixels: 0.24 % / 0.19 %; learned peers
    reach 0.15-0.37 % on such scenes before filtering)."""
    ref, sources, depth_range, gt = _synthetic_case(tmp_path_factory, seed)
    res = PlaneSweepEstimator().estimate(ref, sources, depth_range)
    valid = gt > 0
    keep = valid & (res.confidence >= 0.5)
    rel = rel_error(res.depth, gt)
    assert keep.sum() / valid.sum() >= 0.74
    assert np.median(rel[keep]) < 0.0025
    assert (rel[keep] < 0.01).mean() > 0.82  # the kept pixels are mostly right to 1 % (measured 0.88 / 0.9)
    assert np.isfinite(res.depth).all() and np.isfinite(res.confidence).all()
