"""From depth logits to depth, confidence and the similarity argmax (pure functions)."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def regress_depth(logits: torch.Tensor, hypotheses: torch.Tensor, temperature: float) -> torch.Tensor:
    """Soft-argmax with temperature: logits, hypotheses (B,D,H,W) -> (B,H,W) = Σ_d softmax(t·logits)_d · hyp_d."""
    return torch.sum(F.softmax(logits * temperature, dim=1) * hypotheses, dim=1)  # B,H,W


def photometric_confidence(probability: torch.Tensor) -> torch.Tensor:
    """Max over D of the plain softmax (no temperature): (B,D,H,W) -> (B,H,W)."""
    return probability.max(dim=1)[0]  # B,H,W


def similarity_depth(similarity: torch.Tensor, hypotheses: torch.Tensor) -> torch.Tensor:
    """Hypothesis with the largest summed feature similarity: (B,D,H,W), (B,D,H,W) -> (B,H,W)."""
    index = torch.argmax(similarity, dim=1, keepdim=True)  # B,1,H,W
    return torch.gather(hypotheses, 1, index).squeeze(1)  # B,H,W


def upsample_nearest(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(B,h,w) -> (B,H,W) nearest-neighbour (identity when the size already matches)."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x.unsqueeze(1), list(size), mode="nearest").squeeze(1)  # B,H,W
