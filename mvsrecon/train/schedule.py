"""Optimiser and learning-rate schedule of the official recipe.

* AdamW (betas 0.9, 0.999, eps 1e-8) with two groups: the Twins-SVT backbone (official key
  prefix ``vit.``) at ``vit_lr`` with weight decay, everything else at ``lr`` without. The
  frozen DINO ViT of MVSFormer-P has no gradients and is in no group.
* ``LambdaLR`` with :class:`WarmupCosine`: factor ``k / warmup`` for step k < warmup, then
  ``m + (1 - m) (1 + cos(pi (k - warmup) / (total - warmup))) / 2`` (m = ``min_lr_ratio``).
  As in the official code the factor is evaluated at the number of steps taken so far,
  so the very first update has learning rate 0.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn

from ..model.keymap import ours_to_official
from .config import OptimConfig


class WarmupCosine:
    """Learning-rate factor of step k (picklable, so LambdaLR saves its settings)."""

    def __init__(self, warmup_steps: int, total_steps: int, min_ratio: float):
        self.warmup_steps, self.total_steps, self.min_ratio = int(warmup_steps), int(total_steps), float(min_ratio)

    def __call__(self, step: int) -> float:
        if step < self.warmup_steps:
            return float(step) / float(max(1, self.warmup_steps))
        span = max(1, self.total_steps - self.warmup_steps)
        progress = min(1.0, (step - self.warmup_steps) / span)
        return self.min_ratio + (1.0 - self.min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def parameter_groups(model: nn.Module, conf: OptimConfig) -> list[dict]:
    """[{"name": "vit", ...}, {"name": "cnn", ...}] of the trainable parameters (empty groups left out).

    The split follows the official code: a parameter belongs to the ViT group when its
    official key starts with ``vit.`` (the Twins/DINO backbone itself; the ViT decoder is in
    the CNN group).
    """
    named = {n: p for n, p in model.named_parameters() if p.requires_grad}
    official = ours_to_official({n: p for n, p in named.items()}, model.config.name)
    by_param = {id(p): k for k, p in official.items()}
    vit = [p for p in named.values() if by_param[id(p)].startswith("vit.")]
    cnn = [p for p in named.values() if not by_param[id(p)].startswith("vit.")]
    groups = []
    if vit:
        groups.append({"params": vit, "lr": conf.vit_lr, "weight_decay": conf.weight_decay, "name": "vit"})
    groups.append({"params": cnn, "lr": conf.lr, "weight_decay": 0.0, "name": "cnn"})
    return groups


def build_optimizer(model: nn.Module, conf: OptimConfig) -> torch.optim.AdamW:
    """AdamW over ``parameter_groups`` (defaults betas (0.9, 0.999), eps 1e-8)."""
    return torch.optim.AdamW(parameter_groups(model, conf), lr=conf.lr, weight_decay=conf.weight_decay)


def reset_group_settings(optimizer: torch.optim.Optimizer, conf: OptimConfig) -> None:
    """Set every group's lr / initial_lr / weight decay from ``conf`` (after loading another run's state)."""
    for g in optimizer.param_groups:
        vit = g.get("name") == "vit"
        g["lr"] = g["initial_lr"] = conf.vit_lr if vit else conf.lr
        g["weight_decay"] = conf.weight_decay if vit else 0.0


def build_scheduler(optimizer: torch.optim.Optimizer, conf: OptimConfig, total_steps: int
                    ) -> torch.optim.lr_scheduler.LambdaLR:
    """Warm-up + cosine ``LambdaLR`` over ``total_steps`` optimiser steps."""
    for g in optimizer.param_groups:
        g.setdefault("initial_lr", g["lr"])
    return torch.optim.lr_scheduler.LambdaLR(optimizer, WarmupCosine(conf.warmup_steps, total_steps,
                                                                      conf.min_lr_ratio))


def group_lrs(optimizer: torch.optim.Optimizer) -> dict[str, float]:
    """{group name: current learning rate}."""
    return {g.get("name", str(i)): float(g["lr"]) for i, g in enumerate(optimizer.param_groups)}
