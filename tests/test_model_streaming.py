"""Streaming the source views: equal to the all-at-once computation, any image size, clear errors."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mvsrecon.errors import EstimationError, InputError
from mvsrecon.model import build_mvsformer, make_proj
from mvsrecon.model.cost_volume import CostAccumulator, VisibilityNet, projection_4x4



pytestmark = pytest.mark.usefixtures("one_thread")


def _scene(num_sources: int, H: int, W: int, seed: int = 0):
    """Random images and a ring of source cameras around a reference that is not at the origin."""
    g = torch.Generator().manual_seed(seed)
    images = [torch.randn(1, 3, H, W, generator=g) for _ in range(num_sources + 1)]
    f = 0.9 * W
    K = np.array([[f, 0, (W - 1) / 2], [0, f * 1.02, (H - 1) / 2], [0, 0, 1]], np.float32)
    ref_T = np.eye(4, dtype=np.float32)
    ref_T[:3, 3] = [0.05, -0.02, 0.1]
    poses = [ref_T]
    for i in range(num_sources):
        a = 2 * math.pi * i / num_sources
        yaw = 0.06 * math.cos(a)
        T = np.eye(4, dtype=np.float32)
        T[:3, :3] = [[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0], [-math.sin(yaw), 0, math.cos(yaw)]]
        T[:3, 3] = ref_T[:3, 3] + [0.1 * math.cos(a), 0.1 * math.sin(a), 0.0]
        poses.append(T)
    return images, [make_proj(K, T) for T in poses]


class CountingSources:
    """A lazily indexed source sequence that counts how often each view is loaded."""

    def __init__(self, images, projs):
        self.images, self.projs = images[1:], projs[1:]
        self.loads = [0] * len(self.images)

    def __len__(self):
        return len(self.images)

    def __getitem__(self, i):
        self.loads[i] += 1
        return self.images[i], self.projs[i]


def _official_call(model, images, projs, dmin, dmax, tmp):
    imgs = torch.stack([im[0] for im in images]).unsqueeze(0)  # 1,V,3,H,W
    proj = {}
    for s in range(1, 5):
        p = torch.cat(projs).unsqueeze(0).clone()  # 1,V,2,4,4
        p[:, :, 1, :2, :] *= 2.0 ** (s - 4)
        proj[f"stage{s}"] = p
    dv = torch.linspace(dmin, dmax, 192).unsqueeze(0)
    dv[0, -1] = dmax
    with torch.no_grad():
        return model(imgs, proj, dv, tmp=tmp)


def _assert_same(a: dict, b: dict, path: str = ""):
    assert set(a) == set(b), path
    for k in a:
        if isinstance(a[k], dict):
            _assert_same(a[k], b[k], f"{path}{k}/")
        else:
            assert torch.equal(a[k], b[k]), f"{path}{k} differs (max {(a[k] - b[k]).abs().max():.3g})"


@pytest.fixture(scope="module")
def dino():
    torch.manual_seed(0)
    return build_mvsformer("mvsformer-p")


@pytest.mark.parametrize("variant", ["mvsformer-p", "mvsformer"])
def test_streamed_sources_equal_the_all_at_once_call(variant, dino):
    torch.manual_seed(0)
    model = dino if variant == "mvsformer-p" else build_mvsformer(variant)
    images, projs = _scene(3, 64, 128)
    tmp = [5.0, 2.5, 1.5, 1.0]
    reference = _official_call(model, images, projs, 1.0, 2.5, tmp)
    expected_loads = {"cache": 1, "hybrid": 2, "recompute": 4}
    for policy in ("cache", "hybrid", "recompute"):
        sources = CountingSources(images, projs)
        with torch.no_grad():
            out = model.infer(images[0], projs[0], sources, 1.0, 2.5, tmp, source_features=policy,
                              keep_volumes=True)
        _assert_same(out, reference)
        assert sources.loads == [expected_loads[policy]] * 3, policy
    assert reference["refined_depth"].shape == (1, 64, 128)


def _official_stage_fusion(ref_feat, src_feats, ref_proj, src_projs, hyps, groups, vis):
    """The official StageNet fusion written out as it is there (repeat, F.normalize, list of sources)."""
    B, C, H, W = ref_feat.shape
    D = hyps.shape[1]
    ref_new = projection_4x4(ref_proj)
    volume_sum, vis_sum, sims, weights = 0.0, 0.0, [], []
    for src_feat, src_proj in zip(src_feats, src_projs):
        proj = torch.matmul(projection_4x4(src_proj), torch.inverse(ref_new))
        rot, trans = proj[:, :3, :3], proj[:, :3, 3:4]
        y, x = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32),
                              indexing="ij")
        xyz = torch.stack((x.reshape(-1), y.reshape(-1), torch.ones(H * W))).unsqueeze(0)
        p = (rot @ xyz).unsqueeze(2).repeat(1, 1, D, 1) * hyps.view(B, 1, D, -1) + trans.view(B, 3, 1, 1)
        xy = p[:, :2] / (p[:, 2:3] + 1e-6)
        grid = torch.stack((xy[:, 0] / ((W - 1) / 2) - 1, xy[:, 1] / ((H - 1) / 2) - 1), dim=3)
        warped = F.grid_sample(src_feat, grid.view(B, D * H, W, 2), mode="bilinear", padding_mode="zeros",
                               align_corners=True).view(B, C, D, H, W)
        warped = warped.view(B, groups, C // groups, D, H, W)
        ref_volume = ref_feat.view(B, groups, C // groups, 1, H, W).repeat(1, 1, 1, D, 1, 1)
        corr = (ref_volume * warped).mean(dim=2)
        sims.append((F.normalize(ref_volume, dim=1) * F.normalize(warped, dim=1)).mean(dim=2).sum(dim=1))
        p = F.softmax(corr.sum(dim=1), dim=1)
        w = vis((-p * torch.log(p + 1e-7)).sum(dim=1, keepdim=True))
        weights.append(w)
        volume_sum = volume_sum + corr * w.unsqueeze(1)
        vis_sum = vis_sum + w
    return volume_sum / (vis_sum.unsqueeze(1) + 1e-6), torch.stack(sims).sum(0), torch.cat(weights, 1)


def test_accumulator_matches_the_official_stacked_formulas():
    torch.manual_seed(1)
    vis = VisibilityNet().eval()
    images, projs = _scene(3, 32, 48, seed=2)
    B, C, H, W, D = 1, 16, 32, 48, 6
    ref = torch.randn(B, C, H, W)
    srcs = [torch.randn(B, C, H, W) for _ in range(3)]
    inv = torch.linspace(1 / 3.0, 1.0, D).view(1, D, 1, 1) * (1 + 0.05 * torch.rand(1, 1, H, W))
    hyps = (1.0 / inv).flip(1).contiguous()
    with torch.no_grad():
        want_volume, want_sim, want_w = _official_stage_fusion(ref, srcs, projs[0], projs[1:], hyps, 8, vis)
        for chunk in (1 << 23, C * H * W * 2):  # whole depth axis at once, and two hypotheses per chunk
            acc = CostAccumulator(ref, hyps, projs[0], 8, vis, chunk_elements=chunk, keep_weights=True)
            for f, p in zip(srcs, projs[1:]):
                acc.add(f, p)
            torch.testing.assert_close(acc.fused(), want_volume, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(acc.similarity, want_sim, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(torch.cat(acc.visibility_weights, 1), want_w, rtol=1e-5, atol=1e-6)
    assert want_w.std() > 0  # the weights vary, so the weighting is exercised


def test_odd_size_returns_full_size_maps(dino):
    images, projs = _scene(2, 333, 517, seed=3)
    with torch.no_grad():
        out = dino.infer(images[0], projs[0], CountingSources(images, projs), 0.8, 3.0)
    assert out["refined_depth"].shape == (1, 333, 517)
    assert out["photometric_confidence"].shape == (1, 333, 517)
    assert out["stage1"]["depth"].shape == (1, 42, 65)  # ceil(333/8), ceil(517/8)
    assert out["stage3"]["sim_depth"].shape == (1, 167, 259)
    assert torch.isfinite(out["refined_depth"]).all() and (out["refined_depth"] > 0).all()
    assert "prob_volume" not in out["stage4"]  # keep_volumes=False leaves the D-volumes out


def test_twins_odd_size(dino):
    torch.manual_seed(0)
    model = build_mvsformer("twins")
    images, projs = _scene(1, 101, 150, seed=4)
    with torch.no_grad():
        out = model.infer(images[0], projs[0], CountingSources(images, projs), 1.0, 2.0)
    assert out["refined_depth"].shape == (1, 101, 150)
    assert torch.isfinite(out["photometric_confidence"]).all()


def test_bfloat16_autocast_runs_close_to_float32(dino):
    images, projs = _scene(1, 64, 128, seed=5)
    with torch.no_grad():
        full = dino.infer(images[0], projs[0], CountingSources(images, projs), 1.0, 2.0)
        half = dino.infer(images[0], projs[0], CountingSources(images, projs), 1.0, 2.0,
                          autocast_dtype=torch.bfloat16)
    assert half["refined_depth"].dtype == torch.float32
    assert torch.isfinite(half["refined_depth"]).all()
    assert (half["refined_depth"] - full["refined_depth"]).abs().mean() < 0.1


def test_errors_a_user_can_cause(dino):
    images, projs = _scene(1, 64, 64)
    with pytest.raises(EstimationError, match="at least one source"):
        dino.infer(images[0], projs[0], [], 1.0, 2.0)
    with pytest.raises(EstimationError, match="depth range"):
        dino.infer(images[0], projs[0], CountingSources(images, projs), 2.0, 1.0)
    with pytest.raises(EstimationError, match="size"):
        dino.infer(images[0], projs[0], [(images[1][..., :32], projs[1])], 1.0, 2.0)
    with pytest.raises(InputError, match="temperatures"):
        dino.infer(images[0], projs[0], CountingSources(images, projs), 1.0, 2.0, tmp=[1.0, 2.0])
    with pytest.raises(InputError, match="variant"):
        build_mvsformer("mvsformer-q")
    with pytest.raises(InputError, match="source_features"):
        dino.infer(images[0], projs[0], CountingSources(images, projs), 1.0, 2.0, source_features="all")
