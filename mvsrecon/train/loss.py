"""The official "ce" loss: cross-entropy over each stage's depth hypotheses.

At a pixel with hypotheses sorted by depth ``d_0 < ... < d_{D-1}``, the GT class is the
hypothesis nearest to the GT depth *in depth* (the bin edges are the depth midpoints
``(d_i + d_{i+1}) / 2``; the outermost bins extend by half of their neighbour spacing).
A pixel counts when its GT is valid and inside ``[d_0 - (d_1 - d_0)/2, d_{D-1} + (d_{D-1} -
d_{D-2})/2]``; the stage loss is the mean cross-entropy over the counted pixels (0, with
no gradient, when there are none). The total is the weighted sum over the four stages
(official weights 1, 1, 1, 1). This is ``ce_loss_stage4`` of the official code, except that a
stage without a counted pixel gives 0 instead of NaN.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch
import torch.nn.functional as F


def hypothesis_targets(hypotheses: torch.Tensor, depth_gt: torch.Tensor, mask: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """GT class per pixel and the pixels that count.

    hypotheses (B,D,H,W) in any monotonic order along D, depth_gt (B,H,W), mask (B,H,W) bool
    -> (index (B,H,W) int64 into the hypotheses' own order, valid (B,H,W) bool).
    """
    D = hypotheses.shape[1]
    descending = bool((hypotheses[:, 0] > hypotheses[:, -1]).all()) if D > 1 else False
    d = torch.flip(hypotheses, dims=[1]) if descending else hypotheses  # B,D,H,W ascending
    half = torch.abs(d[:, 1:] - d[:, :-1]) / 2  # B,D-1,H,W
    half = torch.cat([half, half[:, -1:]], dim=1)  # B,D,H,W
    gt = depth_gt.unsqueeze(1)  # B,1,H,W
    lower = d[:, :1] - half[:, :1]  # B,1,H,W
    upper = d[:, -1:] + half[:, -1:]  # B,1,H,W
    in_range = ((gt >= lower) & (gt <= upper)).squeeze(1)  # B,H,W
    index = ((d + half) <= gt).sum(dim=1).clamp_max(D - 1)  # B,H,W
    if descending:
        index = D - 1 - index
    return index.long(), in_range & mask.bool()


def stage_ce_loss(logits: torch.Tensor, hypotheses: torch.Tensor, depth_gt: torch.Tensor,
                  mask: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Mean cross-entropy of one stage: logits, hypotheses (B,D,H,W), depth_gt (B,H,W), mask (B,H,W).

    Returns (loss scalar, number of counted pixels).
    """
    index, valid = hypothesis_targets(hypotheses.detach(), depth_gt, mask)  # B,H,W ; B,H,W
    count = int(valid.sum())
    if count == 0:
        return logits.float().sum() * 0.0, 0
    picked = logits.float().permute(0, 2, 3, 1)[valid]  # N,D
    return F.cross_entropy(picked, index[valid], reduction="mean"), count


def stage_ground_truth(depth: torch.Tensor, mask: torch.Tensor, num_stages: int = 4
                       ) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Full-resolution (B,H,W) GT -> {"stage{s}": (depth, mask)} on the 1/8, 1/4, 1/2, 1 grids.

    Subsampling takes pixel ``(f*i, f*j)`` (what the official ``cv2.resize(..., INTER_NEAREST)``
    to ``(W//f, H//f)`` does for sizes divisible by f), which is where stage pixel (i, j)
    lies under the stage intrinsics ``K`` rows scaled by 1/f.
    """
    out = {}
    for s in range(1, num_stages + 1):
        f = 2 ** (num_stages - s)
        out[f"stage{s}"] = (depth[:, ::f, ::f], mask[:, ::f, ::f])
    return out


def cascade_loss(outputs: Mapping[str, Any], depth: torch.Tensor, mask: torch.Tensor,
                 weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0)) -> tuple[torch.Tensor, dict[str, float]]:
    """Weighted sum of the stage losses of a training-mode ``MVSFormer`` output against full-resolution GT.

    outputs: the model's dict (``outputs["stage{s}"]["prob_volume_pre"]`` logits and
    ``["depth_values"]`` hypotheses); depth (B,H,W) float, mask (B,H,W) bool. Returns
    (total, {"stage1": weighted loss, ..., "pixels_stage1": count, ...}).
    """
    stages = sorted(k for k in outputs if k.startswith("stage"))
    gts = stage_ground_truth(depth, mask, len(stages))
    total = None
    parts: dict[str, float] = {}
    for i, key in enumerate(stages):
        gt, m = gts[key]
        loss, count = stage_ce_loss(outputs[key]["prob_volume_pre"], outputs[key]["depth_values"], gt, m)
        loss = loss * float(weights[i])
        total = loss if total is None else total + loss
        parts[key] = float(loss.detach())
        parts[f"pixels_{key}"] = count
    return total, parts
