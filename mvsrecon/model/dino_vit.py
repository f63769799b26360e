"""DINO ViT-S/16 (the frozen backbone of MVSFormer-P), returning tokens and the last [CLS] attention.

Architecture of ``vit_small`` in the DINO code: 16x16 patch embedding (no norm), a [CLS]
token, learned position embeddings for a 14x14 grid that are resized bicubically to the
input's grid, 12 pre-norm blocks (384 channels, 6 heads, MLP ratio 4, LayerNorm eps 1e-6)
and a final LayerNorm.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .transformer import PreNormBlock, attend


class MultiHeadSelfAttention(nn.Module):
    """Global self-attention that also returns the softmax weights of its first query, the [CLS] token (B,heads,N)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.scale = (dim // heads) ** -0.5
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)  # 3,B,h,N,d
        out, weights = attend(qkv[0], qkv[1], qkv[2], self.scale, first_row=True)  # B,h,N,d ; B,h,N
        out = out.transpose(1, 2).reshape(B, N, C)  # B,N,C
        return self.proj(out), weights


class DinoViT(nn.Module):
    """ViT for DINO weights: ``forward(image) -> (tokens (B,1+h*w,C), cls_attention (B,heads,1+h*w))``.

    ``cls_attention`` is the [CLS] row of the last block's attention softmax, [CLS] column
    included. h, w = H // patch, W // patch.
    """

    def __init__(self, dim: int = 384, depth: int = 12, heads: int = 6, patch: int = 16, pretrain_grid: int = 14):
        super().__init__()
        self.patch = patch
        self.dim = dim
        self.patch_embed = nn.Conv2d(3, dim, patch, stride=patch)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, pretrain_grid ** 2 + 1, dim))
        self.blocks = nn.ModuleList(PreNormBlock(dim, MultiHeadSelfAttention(dim, heads), 4.0, eps=1e-6)
                                    for _ in range(depth))
        self.out_norm = nn.LayerNorm(dim, eps=1e-6)

    def position_embedding(self, height: int, width: int) -> torch.Tensor:
        """Position embeddings (1, 1+h*w, C) for an image of height x width pixels.

        As DINO does: the 14x14 table is resized with bicubic interpolation using the scale
        factors ((h + 0.1) / 14, (w + 0.1) / 14); it is used as is only when the input has
        as many patches as the table and is square.
        """
        n = self.pos_embed.shape[1] - 1
        gh, gw = height // self.patch, width // self.patch
        if gh * gw == n and height == width:
            return self.pos_embed
        side = int(math.sqrt(n))
        table = self.pos_embed[:, 1:].reshape(1, side, side, self.dim).permute(0, 3, 1, 2)  # 1,C,14,14
        table = F.interpolate(table, scale_factor=((gh + 0.1) / side, (gw + 0.1) / side),
                              mode="bicubic", align_corners=False)  # 1,C,gh,gw
        table = table.permute(0, 2, 3, 1).reshape(1, gh * gw, self.dim)  # 1,gh*gw,C
        return torch.cat([self.pos_embed[:, :1], table], dim=1)  # 1,1+gh*gw,C

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, _, H, W = image.shape
        x = self.patch_embed(image).flatten(2).transpose(1, 2)  # B,h*w,C
        x = torch.cat([self.cls_token.expand(B, -1, -1), x], dim=1)  # B,1+h*w,C
        x = x + self.position_embedding(H, W)  # B,1+h*w,C
        cls_attention = None
        for block in self.blocks:
            x, cls_attention = block(x)  # B,1+h*w,C ; B,heads,1+h*w
        return self.out_norm(x), cls_attention  # B,1+h*w,C ; B,heads,1+h*w
