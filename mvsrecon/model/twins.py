"""Twins-SVT-small (``alt_gvt_small``), the trainable backbone of MVSFormer.

Four stages at 1/4, 1/8, 1/16, 1/32 of the input with 64, 128, 256, 512 channels and
2, 2, 10, 4 blocks. Blocks alternate between locally-grouped attention in 7x7 windows
(even blocks) and global attention over a strided sub-sampling of the keys (odd blocks,
stride 8, 4, 2, 1). A depthwise 3x3 "positional" conv follows the first block of each
stage and a LayerNorm ends each stage. Block LayerNorms use eps 1e-6; the patch-embedding
and key-reduction LayerNorms use PyTorch's default 1e-5, as in the Twins code.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .transformer import PreNormBlock, attend


class PatchMerge(nn.Module):
    """Non-overlapping strided conv + LayerNorm: (B,C,H,W) -> tokens (B,(H/s)(W/s),C'), (H/s, W/s)."""

    def __init__(self, in_ch: int, out_ch: int, stride: int):
        super().__init__()
        self.proj = nn.Conv2d(in_ch, out_ch, stride, stride=stride)
        self.norm = nn.LayerNorm(out_ch)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, tuple[int, int]]:
        x = self.proj(x)  # B,C',H/s,W/s
        h, w = x.shape[-2:]
        return self.norm(x.flatten(2).transpose(1, 2)), (h, w)  # B,h*w,C'


def window_padding_bias(h: int, w: int, window: int, device) -> torch.Tensor | None:
    """Additive attention bias (1, windows, 1, ws*ws, ws*ws) for zero-padded windows, or None.

    Reproduces the Twins code exactly, including its quirk: the padded rows and columns are
    marked with ``mask[-pad_b:]`` and ``mask[:, -pad_r:]``, and ``-0:`` selects everything, so
    when either padding is zero every token is marked and no bias is applied. Otherwise a
    query and a key of which exactly one lies in the padding get -1000.
    """
    pad_r, pad_b = (window - w % window) % window, (window - h % window) % window
    if pad_r == 0 or pad_b == 0:
        return None
    hp, wp = h + pad_b, w + pad_r
    mask = torch.zeros(hp, wp, device=device)  # Hp,Wp
    mask[-pad_b:, :] = 1
    mask[:, -pad_r:] = 1
    gh, gw = hp // window, wp // window
    mask = mask.reshape(gh, window, gw, window).transpose(1, 2).reshape(gh * gw, window * window)  # n,ws*ws
    diff = mask.unsqueeze(1) - mask.unsqueeze(2)  # n,ws*ws(query),ws*ws(key)
    bias = torch.zeros_like(diff).masked_fill(diff != 0, -1000.0)  # n,ws*ws,ws*ws
    return bias.reshape(1, gh * gw, 1, window * window, window * window)


class LocallyGroupedAttention(nn.Module):
    """Self-attention inside non-overlapping windows; the map is zero-padded right/bottom to whole windows."""

    def __init__(self, dim: int, heads: int, window: int = 7):
        super().__init__()
        self.heads, self.window = heads, window
        self.scale = (dim // heads) ** -0.5
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        B, N, C = x.shape
        ws, nh = self.window, self.heads
        x = x.view(B, h, w, C)  # B,h,w,C
        x = F.pad(x, (0, 0, 0, (ws - w % ws) % ws, 0, (ws - h % ws) % ws))  # B,Hp,Wp,C
        hp, wp = x.shape[1:3]
        gh, gw = hp // ws, wp // ws
        x = x.reshape(B, gh, ws, gw, ws, C).transpose(2, 3)  # B,gh,gw,ws,ws,C
        qkv = self.qkv(x).reshape(B, gh * gw, ws * ws, 3, nh, C // nh).permute(3, 0, 1, 4, 2, 5)  # 3,B,n,nh,ws²,d
        bias = window_padding_bias(h, w, ws, x.device)  # 1,n,1,ws²,ws² or None
        out, _ = attend(qkv[0], qkv[1], qkv[2], self.scale, bias)  # B,n,nh,ws²,d
        out = out.transpose(2, 3).reshape(B, gh, gw, ws, ws, C)  # B,gh,gw,ws,ws,C
        out = out.transpose(2, 3).reshape(B, hp, wp, C)[:, :h, :w]  # B,h,w,C
        return self.proj(out.reshape(B, N, C))  # B,N,C


class SubsampledGlobalAttention(nn.Module):
    """Global attention whose keys/values come from a ``reduction``-strided conv of the map (+LayerNorm)."""

    def __init__(self, dim: int, heads: int, reduction: int):
        super().__init__()
        self.heads = heads
        self.scale = (dim // heads) ** -0.5
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, dim * 2)
        self.proj = nn.Linear(dim, dim)
        self.reduction = reduction
        if reduction > 1:
            self.reduce = nn.Conv2d(dim, dim, reduction, stride=reduction)
            self.reduce_norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        B, N, C = x.shape
        nh = self.heads
        q = self.q(x).reshape(B, N, nh, C // nh).permute(0, 2, 1, 3)  # B,nh,N,d
        if self.reduction > 1:
            keys = x.permute(0, 2, 1).reshape(B, C, h, w)  # B,C,h,w
            keys = self.reduce(keys).reshape(B, C, -1).permute(0, 2, 1)  # B,M,C  (M = h*w/r²)
            keys = self.reduce_norm(keys)  # B,M,C
        else:
            keys = x  # B,N,C
        kv = self.kv(keys).reshape(B, -1, 2, nh, C // nh).permute(2, 0, 3, 1, 4)  # 2,B,nh,M,d
        out, _ = attend(q, kv[0], kv[1], self.scale)  # B,nh,N,d
        return self.proj(out.transpose(1, 2).reshape(B, N, C))  # B,N,C


class PositionalConv(nn.Module):
    """Conditional position encoding: tokens + depthwise 3x3 conv of the token map."""

    def __init__(self, dim: int):
        super().__init__()
        self.conv = nn.Conv2d(dim, dim, 3, padding=1, groups=dim)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        B, N, C = x.shape
        grid = x.transpose(1, 2).view(B, C, h, w)  # B,C,h,w
        return (self.conv(grid) + grid).flatten(2).transpose(1, 2)  # B,N,C


class TwinsStage(nn.Module):
    """Patch merge, blocks (a positional conv after the first), LayerNorm; returns a (B,C,h,w) map."""

    def __init__(self, in_ch: int, dim: int, stride: int, depth: int, heads: int, reduction: int, window: int = 7):
        super().__init__()
        self.patch_embed = PatchMerge(in_ch, dim, stride)
        attns = [LocallyGroupedAttention(dim, heads, window) if j % 2 == 0 else
                 SubsampledGlobalAttention(dim, heads, reduction) for j in range(depth)]
        self.blocks = nn.ModuleList(PreNormBlock(dim, a, 4.0, eps=1e-6) for a in attns)
        self.pos_conv = PositionalConv(dim)
        self.out_norm = nn.LayerNorm(dim, eps=1e-6)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B = x.shape[0]
        x, (h, w) = self.patch_embed(x)  # B,h*w,C
        for j, block in enumerate(self.blocks):
            x, _ = block(x, h, w)  # B,h*w,C
            if j == 0:
                x = self.pos_conv(x, h, w)  # B,h*w,C
        x = self.out_norm(x)  # B,h*w,C
        return x.reshape(B, h, w, -1).permute(0, 3, 1, 2).contiguous()  # B,C,h,w


class TwinsSVT(nn.Module):
    """``forward(image) -> [maps at 1/4, 1/8, 1/16, 1/32]`` with 64, 128, 256, 512 channels.

    ``unused_final_norm`` and ``unused_classifier`` (the ImageNet head) take no part in the
    forward; they exist because the official checkpoints carry them.
    """

    def __init__(self, dims=(64, 128, 256, 512), depths=(2, 2, 10, 4), heads=(2, 4, 8, 16),
                 reductions=(8, 4, 2, 1), num_classes: int = 1000):
        super().__init__()
        in_chs = (3,) + tuple(dims[:-1])
        strides = (4, 2, 2, 2)
        self.stages = nn.ModuleList(TwinsStage(in_chs[i], dims[i], strides[i], depths[i], heads[i], reductions[i])
                                    for i in range(4))
        self.unused_final_norm = nn.LayerNorm(dims[-1], eps=1e-6)
        self.unused_classifier = nn.Linear(dims[-1], num_classes)

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        maps, x = [], image  # B,3,H,W
        for stage in self.stages:
            x = stage(x)  # B,C_i,H/(4*2^i),W/(4*2^i)
            maps.append(x)
        return maps


# --------------------------------------------------------------------------- stochastic depth (training)

TWINS_DROP_PATH = 0.2
"""Stochastic-depth rate of the last Twins-SVT-small block (official ``alt_gvt_small``)."""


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


def install_drop_path(twins: TwinsSVT, rate: float = TWINS_DROP_PATH) -> list:
    """Stochastic depth on the 18 blocks of ``twins``, as hooks (their handles are returned).

    Block k (in order) drops its attention and MLP branches with probability ``rate * k / 17``
    (official ``drop_path_rate=0.2``).
    """
    blocks = [b for st in twins.stages for b in st.blocks]
    handles = []
    for k, block in enumerate(blocks):
        hook = DropPath(rate * k / max(1, len(blocks) - 1))
        handles.append(block.attn.register_forward_hook(hook))
        handles.append(block.mlp.register_forward_hook(hook))
    return handles
