"""Per-image feature network: FPN encoder, ViT branch fused into the FPN top level, FPN decoder.

The ViT sees the image resized to half resolution (bicubic, align_corners=False). Its
decoded 64-channel map at 1/8 of the image is added to the encoder's 1/8 level, and the
FPN decoder turns the result into the four cascade-stage features.

The work splits into two calls so that a caller can keep the cheap-to-store part and
recompute the rest (see ``mvsformer.py``):

* ``encode(image, vit=None) -> (levels, vit)``: encoder levels [1, 1/2, 1/4, 1/8], the 1/8
  level already fused with the ViT feature (computed unless passed in);
* ``decode(levels, stages) -> {stage: feature}``.
"""
from __future__ import annotations

import contextlib
from typing import Callable

import torch
import torch.nn as nn
import torch.nn.functional as F

from .dino_vit import DinoViT
from .fpn import PyramidDecoder, PyramidEncoder
from .twins import TwinsSVT
from .vit_fusion import DinoFeatureDecoder, TwinsFeatureDecoder

Recorder = Callable[[str, torch.Tensor], None]


class FeatureNet(nn.Module):
    """FPN + ViT features for one image at a time: (B,3,H,W) -> stage features.

    ``vit`` is ``"twins"`` (trainable Twins-SVT-small) or ``"dino"`` (DINO ViT-S/16, frozen:
    its forward runs without gradients when ``freeze_vit``).
    """

    def __init__(self, vit: str, feat_chs=(8, 16, 32, 64), vit_scale: float = 0.5, freeze_vit: bool = False):
        super().__init__()
        self.vit_kind = vit
        self.vit_scale = vit_scale
        self.freeze_vit = freeze_vit
        self.encoder = PyramidEncoder(feat_chs)
        self.decoder = PyramidDecoder(feat_chs)
        if vit == "twins":
            self.twins = TwinsSVT()
            self.vit_decoder = TwinsFeatureDecoder(out_ch=feat_chs[3])
        elif vit == "dino":
            self.dino = DinoViT()
            self.vit_decoder = DinoFeatureDecoder(out_ch=feat_chs[3])
        else:
            raise ValueError(f"unknown ViT kind {vit!r}")

    def vit_feature(self, image: torch.Tensor, record: Recorder | None = None) -> torch.Tensor:
        """ViT branch: (B,3,H,W) -> (B,64,H/8,W/8)."""
        H, W = image.shape[-2:]
        vh, vw = int(H * self.vit_scale), int(W * self.vit_scale)
        small = F.interpolate(image, (vh, vw), mode="bicubic", align_corners=False)  # B,3,H/2,W/2
        grad = torch.no_grad() if self.freeze_vit else contextlib.nullcontext()
        if self.vit_kind == "twins":
            with grad:
                maps = self.twins(small)  # [B,64,H/8,W/8], [B,128,H/16,..], [B,256,H/32,..], [B,512,H/64,..]
            if record:
                for i, m in enumerate(maps):
                    record(f"twins_stage{i + 1}", m)
            out = self.vit_decoder(maps)  # B,64,H/8,W/8
        else:
            with grad:
                tokens, cls_attention = self.dino(small)  # B,1+hw,384 ; B,6,1+hw
            if record:
                record("dino_tokens", tokens)
                record("dino_last_attn_cls", cls_attention)
            grid = (vh // self.dino.patch, vw // self.dino.patch)
            out = self.vit_decoder(tokens, cls_attention, grid)  # B,64,H/8,W/8
        if record:
            record("decoder_vit", out)
        return out

    def encode(self, image: torch.Tensor, vit: torch.Tensor | None = None,
               record: Recorder | None = None) -> tuple[list[torch.Tensor], torch.Tensor]:
        """(B,3,H,W) -> (levels, vit): levels [B,8,H,W], [B,16,H/2,W/2], [B,32,H/4,W/4], [B,64,H/8,W/8]
        with the top level fused with the ViT feature ``vit`` (B,64,H/8,W/8), which is computed
        unless given."""
        levels = self.encoder(image)  # [B,8,H,W], [B,16,H/2,..], [B,32,H/4,..], [B,64,H/8,..]
        if record:
            record("encoder_conv21", levels[2])
            record("encoder_conv31", levels[3])
        if vit is None:
            vit = self.vit_feature(image, record)  # B,64,H/8,W/8
        levels[3] = levels[3] + vit  # B,64,H/8,W/8
        return levels, vit

    def decode(self, levels: list[torch.Tensor], stages=(1, 2, 3, 4)) -> dict[int, torch.Tensor]:
        """Encoder levels -> {stage: feature}: 1: B,64,H/8,W/8; 2: B,32,H/4,..; 3: B,16,H/2,..; 4: B,8,H,W."""
        return self.decoder(levels, stages)

    def forward(self, image: torch.Tensor, record: Recorder | None = None) -> list[torch.Tensor]:
        """(B,3,H,W) -> [stage1 (B,64,H/8,W/8), stage2 (B,32,H/4,..), stage3 (B,16,H/2,..), stage4 (B,8,H,W)]."""
        feats = self.decode(self.encode(image, record=record)[0])  # {1..4: B,C_s,h_s,w_s}
        return [feats[s] for s in (1, 2, 3, 4)]
