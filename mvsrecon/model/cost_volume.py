"""Plane-sweep cost volume: homography warping, group-wise correlation, visibility-weighted fusion.

For each source view the source feature map is warped onto the reference grid at every
per-pixel depth hypothesis. The reference and warped features are correlated group-wise
(G groups of C/G channels: the mean of the channel products in each group), giving a
(B,G,D,H,W) volume per source. The entropy of the softmax over D of the group-summed
correlation measures how peaked (how visible) that source is at each pixel; a small CNN
maps it to a weight in (0,1). The fused volume is the weight-normalised sum over sources.

``CostAccumulator`` fuses the sources one at a time with memory independent of their
number, processing the depth axis in chunks so that no (B,C,D,H,W) warped volume is held
whole. The sum is accumulated in source order, as the official code does, so the streamed
result equals the all-at-once one.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .layers import ConvBnAct, conv_fast, fast_path_ok


def projection_4x4(proj: torch.Tensor) -> torch.Tensor:
    """(B,2,4,4) [extrinsic, K] -> (B,4,4) ``[K @ [R|t]; 0 0 0 1]``."""
    out = proj[:, 0].clone()  # B,4,4
    out[:, :3, :4] = torch.matmul(proj[:, 1, :3, :3], proj[:, 0, :3, :4])  # B,3,4
    return out


def warp_grid(src_proj: torch.Tensor, ref_proj_inv: torch.Tensor, depth: torch.Tensor,
              height: int, width: int) -> torch.Tensor:
    """Sampling grid of the source map for every reference pixel and hypothesis.

    src_proj (B,4,4) and the inverse of the reference's (B,4,4) (both from ``projection_4x4``),
    depth (B,D,H,W) -> grid (B,D*H,W,2) in [-1,1] coordinates for ``grid_sample(align_corners=True)``
    of a map of size height x width. Pixel (x, y) at depth z maps to ``P_src P_ref^-1 [xz, yz, z, 1]``;
    the division by the projected z adds 1e-6 as the official code does.
    """
    B, D = depth.shape[:2]
    proj = torch.matmul(src_proj, ref_proj_inv)  # B,4,4
    rot, trans = proj[:, :3, :3], proj[:, :3, 3:4]  # B,3,3 ; B,3,1
    y, x = torch.meshgrid(torch.arange(height, dtype=torch.float32, device=depth.device),
                          torch.arange(width, dtype=torch.float32, device=depth.device), indexing="ij")
    xyz = torch.stack((x.reshape(-1), y.reshape(-1), torch.ones(height * width, device=depth.device)))  # 3,HW
    rot_xyz = torch.matmul(rot, xyz.unsqueeze(0).repeat(B, 1, 1))  # B,3,HW
    pts = rot_xyz.unsqueeze(2) * depth.reshape(B, 1, D, -1) + trans.reshape(B, 3, 1, 1)  # B,3,D,HW
    xy = pts[:, :2] / (pts[:, 2:3] + 1e-6)  # B,2,D,HW
    gx = xy[:, 0] / ((width - 1) / 2) - 1  # B,D,HW
    gy = xy[:, 1] / ((height - 1) / 2) - 1  # B,D,HW
    return torch.stack((gx, gy), dim=3).reshape(B, D * height, width, 2)  # B,D*H,W,2


class VisibilityNet(nn.Module):
    """Per-pixel entropy (B,1,H,W) -> visibility weight in (0,1) (B,1,H,W)."""

    def __init__(self):
        super().__init__()
        self.conv1 = ConvBnAct(1, 16, 3, act="relu")
        self.conv2 = ConvBnAct(16, 16, 3, act="relu")
        self.conv3 = ConvBnAct(16, 8, 3, act="relu")
        self.out = nn.Conv2d(8, 1, 1)

    def forward(self, entropy: torch.Tensor) -> torch.Tensor:
        if fast_path_ok(entropy, self):  # one channel: give it channels-last strides so the convs run NHWC
            B, _, H, W = entropy.shape
            entropy = entropy.contiguous().as_strided(entropy.shape, (H * W, 1, W, 1))  # B,1,H,W
        x = self.conv3(self.conv2(self.conv1(entropy)))  # B,1,H,W -> B,8,H,W
        if fast_path_ok(x, self):
            return conv_fast(x, self.out.weight, self.out.bias, self.out, "sigmoid")  # B,1,H,W
        return torch.sigmoid(self.out(x))  # B,1,H,W


def correlation_entropy(correlation: torch.Tensor) -> torch.Tensor:
    """Entropy over D of the softmax of the group-summed correlation: (B,G,D,H,W) -> (B,1,H,W)."""
    p = F.softmax(correlation.sum(dim=1), dim=1)  # B,D,H,W
    return (-p * torch.log(p + 1e-7)).sum(dim=1, keepdim=True)  # B,1,H,W


class CostAccumulator:
    """Visibility-weighted fusion of source views, one source at a time.

    ``acc = CostAccumulator(ref_feat (B,C,H,W), hypotheses (B,D,H,W), ref_proj (B,2,4,4), groups, visibility)``,
    then ``acc.add(src_feat (B,C,H,W), src_proj (B,2,4,4))`` per source, then ``acc.fused()``
    -> (B,G,D,H,W). ``similarity`` (B,D,H,W) accumulates, over sources, the sum over groups of
    the channel-mean product of the features L2-normalised across groups (the official
    ``sim_depth`` score). ``visibility_weights`` keeps each source's (B,1,H,W) weight when
    ``keep_weights``.
    """

    def __init__(self, ref_feat: torch.Tensor, hypotheses: torch.Tensor, ref_proj: torch.Tensor, groups: int,
                 visibility: VisibilityNet, chunk_elements: int = 1 << 23, keep_weights: bool = False,
                 with_similarity: bool = True):
        B, C, H, W = ref_feat.shape
        self.B, self.C, self.G, self.H, self.W = B, C, groups, H, W
        self.D = hypotheses.shape[1]
        self.ref = ref_feat.float().reshape(B, groups, C // groups, 1, H, W)  # B,G,Cg,1,H,W
        if with_similarity:
            ref_norm = torch.sqrt((self.ref * self.ref).sum(dim=1)).clamp_min(1e-12)  # B,Cg,1,H,W
            self.inv_ref_norm = 1.0 / ref_norm  # B,Cg,1,H,W
        self.hypotheses = hypotheses.float()  # B,D,H,W
        self.ref_proj_inv = torch.inverse(projection_4x4(ref_proj.float()))  # B,4,4
        self.visibility = visibility
        self.chunk = max(1, chunk_elements // max(1, C * H * W))
        self.with_similarity = with_similarity
        self.volume_sum: torch.Tensor | None = None  # B,G,D,H,W
        self.weight_sum: torch.Tensor | None = None  # B,1,H,W
        self.similarity: torch.Tensor | None = None  # B,D,H,W
        self.visibility_weights: list[torch.Tensor] | None = [] if keep_weights else None
        self.count = 0

    def correlate(self, src_feat: torch.Tensor, src_proj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Group correlation (B,G,D,H,W) and similarity (B,D,H,W) of one source, D in chunks."""
        B, C, G, D, H, W = self.B, self.C, self.G, self.D, self.H, self.W
        src_feat = src_feat.float()
        grid = warp_grid(projection_4x4(src_proj.float()), self.ref_proj_inv, self.hypotheses, H, W)  # B,D*H,W,2
        if torch.is_grad_enabled():  # training: differentiable, out-of-place, no similarity
            warped = F.grid_sample(src_feat, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
            warped = warped.reshape(B, G, C // G, D, H, W)  # B,G,Cg,D,H,W
            return (self.ref * warped).mean(dim=2), None  # B,G,D,H,W
        corr = torch.empty(B, G, D, H, W, device=src_feat.device)  # B,G,D,H,W
        sim = torch.empty(B, D, H, W, device=src_feat.device) if self.with_similarity else None  # B,D,H,W
        for d0 in range(0, D, self.chunk):
            d1 = min(D, d0 + self.chunk)
            warped = F.grid_sample(src_feat, grid[:, d0 * H:d1 * H], mode="bilinear", padding_mode="zeros",
                                   align_corners=True)  # B,C,d*H,W
            warped = warped.reshape(B, G, C // G, d1 - d0, H, W)  # B,G,Cg,d,H,W
            if sim is not None:
                w_sq = torch.zeros(B, C // G, d1 - d0, H, W, device=warped.device)  # B,Cg,d,H,W
                for g in range(G):
                    w_sq.addcmul_(warped[:, g], warped[:, g])  # Σ_g warped² (no full-size temporary)
            prod = warped.mul_(self.ref)  # B,G,Cg,d,H,W  (in place: the warped map is not needed again)
            torch.mean(prod, dim=2, out=corr[:, :, d0:d1])  # B,G,d,H,W
            if sim is not None:
                # Σ_g (ref/|ref|_G)(warped/|warped|_G), averaged over the Cg channels of a group
                dot = prod.sum(dim=1).mul_(self.inv_ref_norm)  # B,Cg,d,H,W
                sim[:, d0:d1] = dot.div_(w_sq.sqrt_().clamp_min_(1e-12)).mean(dim=1)  # B,d,H,W
            del prod, warped
        return corr, sim

    def add(self, src_feat: torch.Tensor, src_proj: torch.Tensor) -> None:
        """Fuse one source view: src_feat (B,C,H,W), src_proj (B,2,4,4) at this stage's resolution."""
        corr, sim = self.correlate(src_feat, src_proj)  # B,G,D,H,W ; B,D,H,W
        weight = self.visibility(correlation_entropy(corr.detach()))  # B,1,H,W
        if self.visibility_weights is not None:
            self.visibility_weights.append(weight)
        if torch.is_grad_enabled():  # keep autograd's saved tensors intact
            weighted = corr * weight.unsqueeze(1)  # B,G,D,H,W
            first = self.volume_sum is None
            self.volume_sum = weighted if first else self.volume_sum + weighted
            self.weight_sum = weight if first else self.weight_sum + weight
        elif self.volume_sum is None:
            self.volume_sum, self.weight_sum = corr.mul_(weight.unsqueeze(1)), weight  # B,G,D,H,W ; B,1,H,W
        else:
            self.volume_sum.add_(corr.mul_(weight.unsqueeze(1)))  # B,G,D,H,W
            self.weight_sum = self.weight_sum + weight  # B,1,H,W
        if sim is not None:
            self.similarity = sim if self.similarity is None else self.similarity.add_(sim)  # B,D,H,W
        self.count += 1

    def fused(self) -> torch.Tensor:
        """Weighted mean over the sources added so far: (B,G,D,H,W). Call once (it divides in place)."""
        if self.volume_sum is None:
            raise ValueError("no source view was added")
        if torch.is_grad_enabled():
            return self.volume_sum / (self.weight_sum.unsqueeze(1) + 1e-6)  # B,G,D,H,W
        return self.volume_sum.div_(self.weight_sum.unsqueeze(1) + 1e-6)  # B,G,D,H,W

