"""Feature pyramid (FPN) of MVSFormer: a 4-level CNN encoder and a top-down decoder.

Both run on channels-last tensors (same shapes, NHWC memory order), the order the CPU
convolution and bilinear-upsampling kernels process fastest.

The encoder sees the full-resolution image and returns maps at 1, 1/2, 1/4 and 1/8 of its
size with 8, 16, 32 and 64 channels. The ViT feature is added to the 1/8 map before the
decoder runs (see ``backbone.py``). The decoder returns the four cascade-stage features:
stage 1 at 1/8 (64 ch), stage 2 at 1/4 (32 ch), stage 3 at 1/2 (16 ch), stage 4 at 1 (8 ch).
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .layers import ConvBnAct, conv_add_, swish


class PyramidEncoder(nn.Module):
    """Image -> maps at scales 1, 1/2, 1/4, 1/8 (conv + BatchNorm + leaky ReLU 0.1 everywhere)."""

    def __init__(self, chs: tuple[int, int, int, int] = (8, 16, 32, 64)):
        super().__init__()
        c0, c1, c2, c3 = chs
        act = "leaky_relu"
        self.scale1 = nn.Sequential(ConvBnAct(3, c0, 7, act=act), ConvBnAct(c0, c0, 5, act=act))
        self.scale2 = nn.Sequential(ConvBnAct(c0, c1, 5, stride=2, act=act), ConvBnAct(c1, c1, 3, act=act),
                                  ConvBnAct(c1, c1, 3, act=act))
        self.scale4 = nn.Sequential(ConvBnAct(c1, c2, 5, stride=2, act=act), ConvBnAct(c2, c2, 3, act=act),
                                     ConvBnAct(c2, c2, 3, act=act))
        self.scale8 = nn.Sequential(ConvBnAct(c2, c3, 3, stride=2, act=act), ConvBnAct(c3, c3, 3, act=act),
                                    ConvBnAct(c3, c3, 3, act=act))

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        image = image.contiguous(memory_format=torch.channels_last)  # B,3,H,W (NHWC order: faster oneDNN convs)
        full = self.scale1(image)  # B,3,H,W -> B,8,H,W
        half = self.scale2(full)  # B,16,H/2,W/2
        quarter = self.scale4(half)  # B,32,H/4,W/4
        eighth = self.scale8(quarter)  # B,64,H/8,W/8
        return [full, half, quarter, eighth]


class PyramidDecoder(nn.Module):
    """Top-down decoder: bilinear x2 upsampling (align_corners=True) plus 1x1 lateral convs.

    ``forward(levels, stages)`` returns ``{stage: feature}``; a caller that needs only the
    coarse stages skips the fine levels.
    """

    def __init__(self, chs: tuple[int, int, int, int] = (8, 16, 32, 64)):
        super().__init__()
        c0, c1, c2, c3 = chs
        self.out_eighth = ConvBnAct(c3, c3, 1, act="swish", conv_bias=True)
        self.lateral_quarter = nn.Conv2d(c2, c3, 1)
        self.out_quarter = ConvBnAct(c3, c2, 3, act="swish", conv_bias=True)
        self.lateral_half = nn.Conv2d(c1, c3, 1)
        self.out_half = ConvBnAct(c3, c1, 3, act="swish", conv_bias=True)
        self.lateral_full = nn.Conv2d(c0, c3, 1)
        self.out_full = ConvBnAct(c3, c0, 3, act="swish", conv_bias=True)

    @staticmethod
    def _up_add(coarse: torch.Tensor, lateral: nn.Conv2d, skip: torch.Tensor) -> torch.Tensor:
        up = F.interpolate(coarse, scale_factor=2, mode="bilinear", align_corners=True)  # B,64,2h,2w
        return conv_add_(up, skip, lateral)  # B,64,2h,2w  (up + lateral(skip))

    def forward(self, levels: list[torch.Tensor], stages=(1, 2, 3, 4)) -> dict[int, torch.Tensor]:
        """Encoder levels -> {stage: feature} for the requested stages (1 = coarsest).

        The top-down chain runs only as far as the finest requested stage, and only the
        requested stages get their output conv.
        """
        full, half, quarter, eighth = levels
        finest = max(stages)
        top = eighth  # B,64,H/8,W/8
        outs = {}
        if 1 in stages:
            outs[1] = self.out_eighth(top)  # B,64,H/8,W/8
        chain = ((self.lateral_quarter, self.out_quarter, quarter), (self.lateral_half, self.out_half, half),
                 (self.lateral_full, self.out_full, full))
        for stage, (lateral, out, skip) in enumerate(chain[:finest - 1], start=2):
            top = self._up_add(top, lateral, skip)  # B,64,2h,2w
            if stage in stages:
                outs[stage] = out(top)  # B,C_s,2h,2w
        return outs


__all__ = ["PyramidEncoder", "PyramidDecoder", "swish"]
