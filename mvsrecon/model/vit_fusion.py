"""Decoders that turn ViT features into a 64-channel map at 1/8 of the image, added to the FPN top level.

Both ViTs see the image at half resolution, so their grids are finer or coarser multiples
of the FPN's 1/8 level:

* ``TwinsFeatureDecoder``: the four Twins maps (1/8, 1/16, 1/32, 1/64 of the image) merged
  top-down, FPN style (transposed conv for 1/64 -> 1/32, bilinear x2 after that).
* ``DinoFeatureDecoder``: the DINO patch tokens (1/32 of the image) gated by the [CLS]
  attention of the last block (a GLU: one branch sees features + attention maps, the
  other the features weighted by the head-averaged attention; their product is
  projected), then upsampled x4 by two transposed convs.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .layers import ConvBnAct, DeconvBnAct, swish


class TwinsFeatureDecoder(nn.Module):
    """[x8 (64ch, 1/8), x16 (128, 1/16), x32 (256, 1/32), x64 (512, 1/64)] -> (B,64,H/8,W/8)."""

    def __init__(self, vit_chs=(64, 128, 256, 512), out_ch: int = 64):
        super().__init__()
        ch = out_ch * 4  # 256
        self.up_64_to_32 = DeconvBnAct(vit_chs[3], ch, act="gelu")
        self.lateral_32 = nn.Conv2d(vit_chs[2], ch, 1)
        self.smooth_32 = ConvBnAct(ch, ch // 2, 3, act="relu", conv_bias=True)
        self.lateral_16 = nn.Conv2d(vit_chs[1], ch // 2, 1)
        self.smooth_16 = ConvBnAct(ch // 2, ch // 4, 3, act="relu", conv_bias=True)
        self.lateral_8 = nn.Conv2d(vit_chs[0], ch // 4, 1)
        self.smooth_8 = ConvBnAct(ch // 4, ch // 4, 3, act="swish", conv_bias=True)

    def forward(self, maps: list[torch.Tensor]) -> torch.Tensor:
        x8, x16, x32, x64 = maps
        x = self.smooth_32(self.up_64_to_32(x64) + self.lateral_32(x32))  # B,128,H/32,W/32
        x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)  # B,128,H/16,W/16
        x = self.smooth_16(x + self.lateral_16(x16))  # B,64,H/16,W/16
        x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)  # B,64,H/8,W/8
        return self.smooth_8(x + self.lateral_8(x8))  # B,64,H/8,W/8


class AttentionGate(nn.Module):
    """GLU over ViT features gated by [CLS] attention maps: (B,C,h,w), (B,heads,h,w) -> (B,out_ch,h,w)."""

    def __init__(self, vit_ch: int, out_ch: int, heads: int):
        super().__init__()
        self.with_attention = ConvBnAct(vit_ch + heads, vit_ch, 3, act="swish", conv_bias=True)
        self.attention_weighted = ConvBnAct(vit_ch, vit_ch, 3, act="swish", conv_bias=True)
        self.proj = nn.Conv2d(vit_ch, out_ch, 1)

    def forward(self, feat: torch.Tensor, attention: torch.Tensor) -> torch.Tensor:
        a = self.with_attention(torch.cat([feat, attention], dim=1))  # B,C,h,w
        b = self.attention_weighted(feat * attention.mean(dim=1, keepdim=True))  # B,C,h,w
        return self.proj(a * b)  # B,out_ch,h,w


class DinoFeatureDecoder(nn.Module):
    """DINO tokens (B,1+h*w,C) and [CLS] attention (B,heads,1+h*w) -> (B,64,4h,4w)."""

    def __init__(self, vit_ch: int = 384, out_ch: int = 64, heads: int = 6):
        super().__init__()
        self.gate = AttentionGate(vit_ch, out_ch * 4, heads)
        self.up1 = DeconvBnAct(out_ch * 4, out_ch * 2, act="gelu")
        self.up2 = DeconvBnAct(out_ch * 2, out_ch, act="gelu")

    def forward(self, tokens: torch.Tensor, cls_attention: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
        B, _, C = tokens.shape
        h, w = grid
        feat = tokens[:, 1:].reshape(B, h, w, C).permute(0, 3, 1, 2).contiguous()  # B,C,h,w
        attention = cls_attention[:, :, 1:].reshape(B, -1, h, w)  # B,heads,h,w
        x = self.gate(feat, attention)  # B,256,h,w
        return self.up2(self.up1(x))  # B,128,2h,2w -> B,64,4h,4w


__all__ = ["TwinsFeatureDecoder", "DinoFeatureDecoder", "AttentionGate", "swish"]
