"""Multi-scale sampler (sizes, aspect ratios, sub-batches, determinism) and K consistency of resize + crop."""
from __future__ import annotations

import numpy as np
import pytest

from mvsrecon.errors import InputError
from mvsrecon.train.config import OFFICIAL_SCALES, PRESETS, ScaleConfig, load_config
from mvsrecon.train.crop import crop_view, resize_factor, resize_view, resized_size, scale_intrinsics
from mvsrecon.train.sampler import MultiScaleSampler, candidate_sizes, sub_batch_for


def test_candidate_sizes_are_multiples_of_64_with_long_side_and_aspect_in_range():
    sizes = candidate_sizes(512, 1280, 0.67, 0.8)
    assert (384, 512) in sizes and (1024, 1280) in sizes and (512, 640) in sizes
    assert (512, 512) not in sizes and (320, 512) not in sizes  # aspect 1 and 0.625
    for h, w in sizes:
        assert h % 64 == 0 and w % 64 == 0
        assert 512 <= w <= 1280 and 0.67 - 1e-6 <= h / w <= 0.8 + 1e-6


def test_random_plan_covers_the_range_and_keeps_the_global_batch():
    conf = ScaleConfig()  # defaults: 512..1280, 0.67..0.8, batch 8, official twins sub-batches
    sampler = MultiScaleSampler(100, conf, seed=5)
    assert sampler.steps_per_epoch == 12  # incomplete last batch dropped
    plans = [sampler.plan(s) for s in range(60)]
    sizes = {p.size for p in plans}
    assert len(sizes) > 10
    for p in plans:
        h, w = p.size
        assert h % 64 == 0 and w % 64 == 0 and 512 <= w <= 1280 and 0.67 - 1e-6 <= h / w <= 0.8 + 1e-6
        assert len(p.samples) == 8 and 8 % p.sub_batch == 0
        assert p.sub_batch == (4 if h < 704 else 2 if h < 896 else 1)
    # an epoch visits distinct samples; the plan is a pure function of (seed, step)
    epoch0 = [i for p in plans[:12] for i in p.samples]
    assert len(set(epoch0)) == 96
    assert MultiScaleSampler(100, conf, seed=5).plan(37) == plans[37]
    assert MultiScaleSampler(100, conf, seed=6).plan(37) != plans[37]
    assert plans[12].epoch == 1 and plans[12].index == 0


def test_official_cycle_walks_the_table_largest_first_every_epoch():
    conf = load_config("dtu-mvsformer", {"data.root": "x"}).scales
    sampler = MultiScaleSampler(8 * 30, conf, seed=0)
    table = [tuple(s) for s in reversed(OFFICIAL_SCALES)]
    assert [sampler.plan(s).size for s in range(27)] == table + table[:2]
    assert sampler.plan(30).size == table[0]  # epoch 1 restarts the walk
    assert sampler.plan(0).sub_batch == 1 and sampler.plan(24).sub_batch == 4  # 1024 -> 1; 512 -> 4
    dino = MultiScaleSampler(8 * 30, load_config("dtu-mvsformer-p", {"data.root": "x"}).scales, seed=0)
    assert dino.plan(0).sub_batch == 2


def test_sub_batch_lookup_and_bad_tables():
    table = {"512": 4, "704": 2, "896": 1}
    assert [sub_batch_for(h, table) for h in (384, 512, 640, 704, 960)] == [4, 4, 4, 2, 1]
    with pytest.raises(InputError, match="multiples of 64"):
        MultiScaleSampler(16, ScaleConfig(sizes=[[100, 128]]), 0)
    with pytest.raises(InputError, match="fewer than one batch"):
        MultiScaleSampler(3, ScaleConfig(), 0)
    with pytest.raises(InputError, match="divisor"):
        load_config("synthetic", {"data.root": "x", "scales.sub_batch": {"64": 3}})
    assert "synthetic" in PRESETS


def _project(K, T, X):
    x = K @ (T[:3, :3] @ X + T[:3, 3])
    return x[:2] / x[2]


def test_resize_and_crop_keep_projections_consistent_with_the_image():
    """A bright dot drawn at a 3D point's projection is found at the point's projection with the new K."""
    rng = np.random.default_rng(0)
    K = np.array([[300.0, 0.0, 159.3], [0.0, 310.0, 121.7], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 0.5]
    H, W = 240, 320
    checked = 0
    for trial in range(8):
        X = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), rng.uniform(2.0, 4.0)])
        u, v = _project(K, T, X)
        yy, xx = np.mgrid[0:H, 0:W]
        blob = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 4.0 ** 2))
        image = np.repeat((blob * 255).astype(np.uint8)[..., None], 3, axis=2)
        crop = (128, 192)
        scale = resize_factor(H, W, crop, rng.uniform(1.0, 1.2), 0.3, 1.0)
        img2, K2, _, _ = resize_view(image, K, resized_size(H, W, scale))
        y0, x0 = int(rng.integers(0, img2.shape[0] - crop[0] + 1)), int(rng.integers(0, img2.shape[1] - crop[1] + 1))
        img3, K3, _, _ = crop_view(img2, K2, y0, x0, crop)
        u3, v3 = _project(K3, T, X)
        w = img3[..., 0].astype(np.float64)
        if w.sum() < 255 * 20:  # the dot left the crop
            continue
        ys, xs = np.mgrid[0:crop[0], 0:crop[1]]
        cu, cv = (w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()
        if 8 < u3 < crop[1] - 8 and 8 < v3 < crop[0] - 8:
            assert abs(cu - u3) < 0.05 and abs(cv - v3) < 0.05, (trial, cu, u3, cv, v3)  # official: 0.2 px off
            checked += 1
    assert checked >= 3
    # the official K scaling (cx * s) misplaces the point by 0.5 (1 - s) px; ours does not
    s = 0.5
    assert scale_intrinsics(K, s, s)[0, 2] == pytest.approx(s * K[0, 2] - 0.5 * (1 - s))


def test_resize_factor_always_fits_the_crop():
    for (H, W), crop in [((96, 128), (64, 64)), ((1200, 1600), (1024, 1280)), ((576, 768), (1024, 1280)),
                         ((1200, 1600), (512, 640)), ((101, 203), (64, 192))]:
        for e in (1.0, 1.1, 1.2):
            s = resize_factor(H, W, crop, e, 0.45, 1.0)
            h, w = resized_size(H, W, s)
            assert h >= crop[0] and w >= crop[1]
    # the official DTU rule: 512x640 crops from 1200x1600 are clipped to 0.45 when e = 1
    assert resize_factor(1200, 1600, (512, 640), 1.0, 0.45, 1.0) == pytest.approx(0.45)
