"""The training-mode cascade of MVSFormer, run on the parameters of our ``MVSFormer`` module.

Training needs a forward that differs from inference in the ways the official training
code does (``models/mvsformer_model.py`` in training mode):

* the feature network sees the reference and sources of a sample as one batch of B*V
  images, so its BatchNorm statistics are taken over every view;
* the visibility CNN sees the entropy of the *detached* correlation (no gradient flows
  from the visibility weights into the features through the entropy);
* each stage's depth is the hard argmax over the hypotheses (not a soft-argmax), and the
  next stage re-centres on it, detached;
* the ViT of MVSFormer-P runs without gradients; Twins-SVT blocks use stochastic depth
  (drop-path rate rising linearly from 0 to 0.2 over the 18 blocks, ``install_drop_path``).

The cost volume is built in float32 with autocast off, as in the official code; the
feature network and the 3D U-Nets run under autocast when it is on.

This module only reads the model's submodules (``features``, ``stages[i].visibility``,
``stages[i].regularizer``), so the trained parameters are the model's own and export with
the official key table. (The inference path ``MVSFormer.forward`` uses in-place operations
that autograd cannot differentiate through, hence this separate, out-of-place cascade.)
"""
from __future__ import annotations

import contextlib
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..errors import InputError
from ..model.cost_volume import correlation_entropy, projection_4x4, warp_grid
from ..model.hypotheses import initial_inverse_hypotheses, refined_inverse_hypotheses
from ..model.regularization import CostUNet3D

TRAIN_MULTIPLE = 64
"""Training images must have H and W divisible by this (the network's pyramid depth)."""

TWINS_DROP_PATH = 0.2
"""Stochastic-depth rate of the last Twins-SVT-small block (official ``alt_gvt_small``)."""


def unet_logits(net: CostUNet3D, volume: torch.Tensor) -> torch.Tensor:
    """The 3D U-Net of one stage, out of place (differentiable): (B,G,D,H,W) -> logits (B,D,H,W)."""
    skip1 = net.enc1(volume)  # B,16,D/s,H/2,W/2
    skip2 = net.enc2(skip1)  # B,32,D/s²,H/4,W/4
    x = net.enc3(skip2)  # B,64,D/s³,H/8,W/8
    x = net.up3(x) + skip2  # B,32,D/s²,H/4,W/4
    x = net.up2(x) + skip1  # B,16,D/s,H/2,W/2
    x = net.up1(x) + volume.to(x.dtype)  # B,8,D,H,W
    return net.to_logits(x).squeeze(1)  # B,D,H,W


def fused_cost_volume(ref_feat: torch.Tensor, src_feats: torch.Tensor, ref_proj: torch.Tensor,
                      src_projs: torch.Tensor, hypotheses: torch.Tensor, groups: int,
                      visibility: nn.Module) -> torch.Tensor:
    """Visibility-weighted mean of the group correlations of every source, in float32.

    ref_feat (B,C,H,W), src_feats (B,S,C,H,W), ref_proj (B,2,4,4), src_projs (B,S,2,4,4) at this
    stage's grid, hypotheses (B,D,H,W) -> (B,G,D,H,W).
    """
    B, C, H, W = ref_feat.shape
    D = hypotheses.shape[1]
    ref = ref_feat.float().reshape(B, groups, C // groups, 1, H, W)  # B,G,Cg,1,H,W
    ref_inv = torch.inverse(projection_4x4(ref_proj.float()))  # B,4,4
    volume_sum, weight_sum = None, None
    for i in range(src_feats.shape[1]):
        grid = warp_grid(projection_4x4(src_projs[:, i].float()), ref_inv, hypotheses.float(), H, W)  # B,D*H,W,2
        warped = F.grid_sample(src_feats[:, i].float(), grid, mode="bilinear", padding_mode="zeros",
                               align_corners=True)  # B,C,D*H,W
        warped = warped.reshape(B, groups, C // groups, D, H, W)  # B,G,Cg,D,H,W
        corr = (ref * warped).mean(dim=2)  # B,G,D,H,W
        weight = visibility(correlation_entropy(corr.detach()))  # B,1,H,W
        weighted = corr * weight.unsqueeze(1)  # B,G,D,H,W
        volume_sum = weighted if volume_sum is None else volume_sum + weighted
        weight_sum = weight if weight_sum is None else weight_sum + weight
    return volume_sum / (weight_sum.unsqueeze(1) + 1e-6)  # B,G,D,H,W


def argmax_depth(logits: torch.Tensor, hypotheses: torch.Tensor) -> torch.Tensor:
    """The hypothesis with the largest logit: (B,D,H,W), (B,D,H,W) -> (B,H,W)."""
    index = logits.argmax(dim=1, keepdim=True)  # B,1,H,W
    return torch.gather(hypotheses, 1, index).squeeze(1)  # B,H,W


def training_forward(model: nn.Module, imgs: torch.Tensor, proj: dict[str, torch.Tensor],
                     depth_min: torch.Tensor, depth_max: torch.Tensor,
                     autocast_dtype: torch.dtype | None = None) -> dict[str, dict[str, torch.Tensor]]:
    """The official training-mode cascade.

    imgs (B,V,3,H,W) normalised, view 0 the reference, H and W multiples of 64;
    proj {"stage1".."stage4": (B,V,2,4,4)} with K scaled to each stage's grid (1/8 .. 1);
    depth_min, depth_max (B,). Returns ``{"stage{s}": {"logits" (B,D,h,w), "hypotheses"
    (B,D,h,w), "depth" (B,h,w) argmax}}``.
    """
    if imgs.dim() != 5 or imgs.shape[1] < 2:
        raise InputError(f"imgs must be (B,V,3,H,W) with V >= 2, got {tuple(imgs.shape)}")
    B, V, _, H, W = imgs.shape
    if H % TRAIN_MULTIPLE or W % TRAIN_MULTIPLE:
        raise InputError(f"training images must be multiples of {TRAIN_MULTIPLE} in both sides, got {H}x{W}",
                         fix="use crop sizes that are multiples of 64 (see the sampler's sizes)")
    config = model.config
    if autocast_dtype is None or autocast_dtype == torch.float32:
        amp = contextlib.nullcontext
    else:
        def amp():
            return torch.autocast(device_type=imgs.device.type, dtype=autocast_dtype)
    with amp():
        feats = model.features(imgs.reshape(B * V, 3, H, W))  # 4 x B*V,C_s,h_s,w_s
    out: dict[str, dict[str, Any]] = {}
    depth = hyps = None
    for si, stage in enumerate(model.stages):
        f = feats[si]
        C, h, w = f.shape[1:]
        f = f.reshape(B, V, C, h, w)  # B,V,C,h,w
        D = config.num_hypotheses[si]
        if si == 0:
            hyps = initial_inverse_hypotheses(depth_min.float(), depth_max.float(), D, h, w)  # B,D,h,w
        else:
            hyps = refined_inverse_hypotheses(depth.detach(), hyps, D, config.range_ratios[si], h, w)  # B,D,h,w
        p = proj[f"stage{si + 1}"]  # B,V,2,4,4
        with torch.autocast(device_type=imgs.device.type, enabled=False):
            volume = fused_cost_volume(f[:, 0], f[:, 1:], p[:, 0], p[:, 1:], hyps, config.groups,
                                       stage.visibility)  # B,G,D,h,w
        with amp():
            logits = unet_logits(stage.regularizer, volume).float()  # B,D,h,w
        depth = argmax_depth(logits.detach(), hyps)  # B,h,w
        out[f"stage{si + 1}"] = {"logits": logits, "hypotheses": hyps, "depth": depth}
    return out


# --------------------------------------------------------------------------- stochastic depth


class DropPath:
    """Forward hook that drops a residual branch per sample with probability ``rate`` (training only).

    Kept samples are scaled by 1/(1-rate), as timm's ``DropPath``; the random draw uses the
    torch generator of the output's device, so it is reproduced by restoring the RNG state.
    """

    def __init__(self, rate: float):
        self.rate = float(rate)

    def __call__(self, module: nn.Module, inputs, output):
        if not module.training or self.rate <= 0.0:
            return output
        extra = None
        if isinstance(output, tuple):
            output, extra = output
        keep = 1.0 - self.rate
        shape = (output.shape[0],) + (1,) * (output.dim() - 1)
        mask = torch.floor(keep + torch.rand(shape, dtype=output.dtype, device=output.device))  # B,1,..
        output = output.div(keep) * mask
        return output if extra is None else (output, extra)


def install_drop_path(model: nn.Module, rate: float = TWINS_DROP_PATH) -> list:
    """Stochastic depth on the Twins-SVT blocks of an ``mvsformer`` model: returns the hook handles.

    Block k of the 18 (in order) drops its attention and MLP branches with probability
    ``rate * k / 17`` (official ``drop_path_rate=0.2``). No-op (empty list) for MVSFormer-P,
    whose frozen DINO ViT has no stochastic depth.
    """
    twins = getattr(model.features, "twins", None)
    if twins is None or rate <= 0.0:
        return []
    blocks = [b for st in twins.stages for b in st.blocks]
    handles = []
    for k, block in enumerate(blocks):
        hook = DropPath(rate * k / max(1, len(blocks) - 1))
        handles.append(block.attn.register_forward_hook(hook))
        handles.append(block.mlp.register_forward_hook(hook))
    return handles
