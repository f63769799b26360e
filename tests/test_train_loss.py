"""The official "ce" training loss on hand-computed values."""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from mvsrecon.train.loss import cascade_loss, hypothesis_targets, stage_ce_loss, stage_ground_truth


def _hyps(values, h=1, w=1):
    """(1,D,h,w) hypotheses, the same at every pixel."""
    return torch.tensor(values, dtype=torch.float32).reshape(1, -1, 1, 1).expand(1, len(values), h, w).clone()


def test_targets_are_nearest_hypothesis_in_depth_with_half_bins_outside():
    # far -> near, as the network orders them: 8, 4, 2, 1 (uniform in inverse depth)
    hyps = _hyps([8.0, 4.0, 2.0, 1.0], 1, 8)
    # ascending d = 1, 2, 4, 8; edges: lower 1 - 0.5 = 0.5, midpoints 1.5, 3, 6, upper 8 + 2 = 10
    gt = torch.tensor([[[0.4, 0.6, 1.4, 1.6, 2.9, 5.9, 6.1, 10.5]]])
    index, valid = hypothesis_targets(hyps, gt, torch.ones_like(gt, dtype=torch.bool))
    # our (far -> near) indices: depth 1 -> 3, 2 -> 2, 4 -> 1, 8 -> 0
    assert valid.tolist() == [[[False, True, True, True, True, True, True, False]]]
    assert index[valid].tolist() == [3, 3, 2, 2, 1, 0]


def test_targets_respect_the_validity_mask_and_the_upper_edge():
    hyps = _hyps([8.0, 4.0, 2.0, 1.0], 1, 3)
    gt = torch.tensor([[[10.0, 3.0, 3.0]]])  # exactly the upper edge counts (official: out only if gt > max)
    mask = torch.tensor([[[True, True, False]]])
    index, valid = hypothesis_targets(hyps, gt, mask)
    assert valid.tolist() == [[[True, True, False]]]
    assert index[0, 0, 0] == 0 and index[0, 0, 1] == 1  # 3.0 sits on the 2|4 edge -> the bin of 4


def test_stage_loss_is_mean_cross_entropy_over_counted_pixels():
    hyps = _hyps([8.0, 4.0, 2.0, 1.0], 1, 3)
    logits = torch.tensor([[1.0, 0.0, -1.0], [2.0, 0.5, 0.0], [0.0, 3.0, 1.0], [-1.0, 0.0, 0.0]]).reshape(1, 4, 1, 3)
    gt = torch.tensor([[[7.0, 1.1, 100.0]]])  # classes 0 and 3; the third is out of range
    loss, count = stage_ce_loss(logits, hyps, gt, torch.ones_like(gt, dtype=torch.bool))
    col0 = [1.0, 2.0, 0.0, -1.0]
    col1 = [0.0, 0.5, 3.0, 0.0]
    ce0 = -col0[0] + math.log(sum(math.exp(v) for v in col0))
    ce1 = -col1[3] + math.log(sum(math.exp(v) for v in col1))
    assert count == 2
    assert loss.item() == pytest.approx((ce0 + ce1) / 2, rel=1e-6)


def test_stage_loss_without_counted_pixels_is_zero_not_nan_and_keeps_the_graph():
    hyps = _hyps([8.0, 4.0, 2.0, 1.0], 2, 2)
    logits = torch.randn(1, 4, 2, 2, requires_grad=True)
    loss, count = stage_ce_loss(logits, hyps, torch.zeros(1, 2, 2), torch.zeros(1, 2, 2, dtype=torch.bool))
    assert count == 0 and loss.item() == 0.0
    loss.backward()
    assert torch.all(logits.grad == 0)


def test_per_pixel_hypotheses_and_gradient_matches_softmax_minus_onehot():
    hyps = torch.tensor([[5.0, 4.0, 3.0], [9.0, 6.0, 3.0]]).T.reshape(1, 3, 1, 2)  # two pixels, own hypotheses
    gt = torch.tensor([[[4.2, 8.0]]])
    logits = torch.zeros(1, 3, 1, 2, requires_grad=True)
    loss, count = stage_ce_loss(logits, hyps, gt, torch.ones(1, 1, 2, dtype=torch.bool))
    loss.backward()
    assert count == 2 and loss.item() == pytest.approx(math.log(3))
    onehot = torch.zeros(1, 3, 1, 2)
    onehot[0, 1, 0, 0] = 1  # 4.2 nearest to 4
    onehot[0, 0, 0, 1] = 1  # 8.0 nearest to 9 (midpoint 7.5)
    assert torch.allclose(logits.grad, (F.softmax(logits.detach(), 1) - onehot) / 2)


def test_stage_ground_truth_takes_every_f_th_pixel_from_the_top_left():
    depth = torch.arange(64.0).reshape(1, 8, 8)
    gts = stage_ground_truth(depth, depth > 10)
    assert gts["stage1"][0].tolist() == [[[0.0]]]
    assert gts["stage2"][0].tolist() == [[[0.0, 4.0], [32.0, 36.0]]]
    assert gts["stage4"][0].shape == (1, 8, 8)
    assert gts["stage3"][1][0, 0, 0].item() is False and gts["stage3"][1][0, 1, 1].item() is True


def test_cascade_loss_weights_and_sums_the_stages():
    torch.manual_seed(0)
    depth = torch.full((1, 8, 8), 2.5)
    mask = torch.ones(1, 8, 8, dtype=torch.bool)
    outputs = {}
    for s, n in zip(range(1, 5), (1, 2, 4, 8)):
        outputs[f"stage{s}"] = {"prob_volume_pre": torch.randn(1, 4, n, n), "depth_values": _hyps([8.0, 4.0, 2.0, 1.0], n, n)}
    outputs["refined_depth"] = torch.zeros(1, 8, 8)  # top-level entries of the model's dict are not stages
    total, parts = cascade_loss(outputs, depth, mask, (1.0, 0.5, 0.0, 2.0))
    single = {}
    for k in ("stage1", "stage2", "stage3", "stage4"):
        logits, hyps = outputs[k]["prob_volume_pre"], outputs[k]["depth_values"]
        f = 8 // logits.shape[2]
        single[k] = stage_ce_loss(logits, hyps, depth[:, ::f, ::f], mask[:, ::f, ::f])[0].item()
    assert parts["stage3"] == 0.0
    assert parts["stage2"] == pytest.approx(0.5 * single["stage2"])
    assert total.item() == pytest.approx(single["stage1"] + 0.5 * single["stage2"] + 2.0 * single["stage4"], rel=1e-6)
    assert parts["pixels_stage1"] == 1 and parts["pixels_stage4"] == 64
