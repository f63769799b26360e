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


ATTENTION_CHUNK_ELEMENTS = 1 << 24
"""Query rows are processed in chunks so that no more than this many attention logits (64 MB
in float32) exist at once: the ViTs' global attention is quadratic in the token count."""


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float,
           bias: torch.Tensor | None = None, first_row: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Softmax attention: q (...,Nq,d), k, v (...,Nk,d) -> (out (...,Nq,d), weights of query 0 (...,Nk) or None).

    ``(q @ k^T) * scale (+ bias)``, softmax over keys, times v, in that order (as the
    official code, so that results agree to float rounding), a chunk of query rows at a time.
    ``bias`` broadcasts against the (...,Nq,Nk) logits; with ``first_row`` the softmax weights
    of the first query are returned too.
    """
    nq, nk = q.shape[-2], k.shape[-2]
    rows = max(1, ATTENTION_CHUNK_ELEMENTS // max(1, q[..., :1, :1].numel() * nk))
    outs, first = [], None
    for r0 in range(0, nq, rows):
        logits = (q[..., r0:r0 + rows, :] @ k.transpose(-2, -1)) * scale  # ...,n,Nk
        if bias is not None:
            logits = logits + (bias if bias.shape[-2] == 1 else bias[..., r0:r0 + rows, :])  # ...,n,Nk
        weights = logits.softmax(dim=-1)  # ...,n,Nk
        if first_row and r0 == 0:
            first = weights[..., 0, :]  # ...,Nk
        outs.append(weights @ v)  # ...,n,d
        del logits, weights
    return (outs[0] if len(outs) == 1 else torch.cat(outs, dim=-2)), first  # ...,Nq,d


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
