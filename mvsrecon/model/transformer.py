"""Transformer pieces shared by the two ViT backbones: the MLP and the pre-norm block."""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


class MLP(nn.Module):
    """Linear -> GELU (exact, erf) -> Linear."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))  # B,N,C -> B,N,hidden -> B,N,C


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float,
           bias: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Softmax attention: q (...,Nq,d), k, v (...,Nk,d) -> (out (...,Nq,d), weights (...,Nq,Nk)).

    ``(q @ k^T) * scale (+ bias)``, softmax over keys, times v, in that order (as the
    official code, so that results agree to float rounding).
    """
    logits = (q @ k.transpose(-2, -1)) * scale  # ...,Nq,Nk
    if bias is not None:
        logits = logits + bias  # ...,Nq,Nk
    weights = logits.softmax(dim=-1)  # ...,Nq,Nk
    return weights @ v, weights  # ...,Nq,d ; ...,Nq,Nk


class PreNormBlock(nn.Module):
    """``x + attn(norm(x))`` then ``x + mlp(norm(x))``; ``attn`` is any module called as ``attn(x, *args)``.

    Returns ``(x, extra)`` where ``extra`` is whatever second value ``attn`` returns (or None).
    """

    def __init__(self, dim: int, attn: nn.Module, mlp_ratio: float = 4.0, eps: float = 1e-6):
        super().__init__()
        self.attn_norm = nn.LayerNorm(dim, eps=eps)
        self.attn = attn
        self.mlp_norm = nn.LayerNorm(dim, eps=eps)
        self.mlp = MLP(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor, *args) -> tuple[torch.Tensor, torch.Tensor | None]:
        y = self.attn(self.attn_norm(x), *args)  # B,N,C (or (B,N,C), extra)
        extra = None
        if isinstance(y, tuple):
            y, extra = y
        x = x + y  # B,N,C
        x = x + self.mlp(self.mlp_norm(x))  # B,N,C
        return x, extra
