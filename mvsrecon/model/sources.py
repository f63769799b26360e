"""Source-view feature store: computes each source's stage features when first needed.

The cascade visits every source once per stage (a stage's hypotheses depend on the
previous stage's estimate at every pixel), but each stage needs a different FPN level.
What to keep between visits is a memory/compute trade-off, chosen by ``policy``:

=============  ===========================================  =====================================
policy         kept per source between stages               extra work per source
=============  ===========================================  =====================================
``cache``      the stage 2, 3, 4 features (all of them)     none (one backbone pass)
``hybrid``     stage 2 and 3 features + the ViT map         encoder + decoder again for stage 4
``recompute``  the ViT map only (64 ch at 1/8)              encoder + decoder at stages 2, 3, 4
=============  ===========================================  =====================================

``recompute`` is the default of ``MVSFormer.infer``: memory stays flat for any number of
sources, at the cost of re-running the encoder and decoder at stages 2-4 (the ViT runs once).
"""
from __future__ import annotations

import contextlib
from typing import Callable

import torch

from .backbone import FeatureNet

POLICIES = {
    # policy: (stages whose features are kept after the first visit, keep the ViT map)
    "cache": ({2, 3, 4}, False),
    "hybrid": ({2, 3}, True),
    "recompute": (set(), True),
}


class SourceFeatureStore:
    """``store.feature(i, stage)`` -> (B,C_s,h_s,w_s) feature of source ``i`` (0-based) at ``stage`` (1..4).

    ``load_image(i)`` returns the (padded, normalised) (B,3,H,W) image of source ``i``; it is
    called once per backbone pass, so a lazy loader keeps at most one source image in memory.
    Stages must be requested in increasing order; each kept feature is released once used.
    """

    def __init__(self, net: FeatureNet, load_image: Callable[[int], torch.Tensor], policy: str = "recompute",
                 amp: Callable[[], contextlib.AbstractContextManager] = contextlib.nullcontext):
        if policy not in POLICIES:
            raise ValueError(f"unknown source-feature policy {policy!r}; choose one of {sorted(POLICIES)}")
        self.net, self.load_image = net, load_image
        self.keep_stages, self.keep_vit = POLICIES[policy]
        self.amp = amp
        self.kept: dict[tuple[int, int], torch.Tensor] = {}
        self.vit: dict[int, torch.Tensor] = {}

    def feature(self, i: int, stage: int) -> torch.Tensor:
        kept = self.kept.pop((i, stage), None)
        if kept is not None:
            return kept
        wanted = {stage} | (self.keep_stages if stage == 1 else set())
        image = self.load_image(i)  # B,3,H,W
        with self.amp():
            levels, vit = self.net.encode(image, vit=self.vit.get(i))  # levels ; B,64,H/8,W/8
            feats = self.net.decode(levels, wanted)  # {stage: B,C_s,h_s,w_s}
        del image, levels
        if self.keep_vit and stage < 4:
            self.vit[i] = vit
        elif stage == 4:
            self.vit.pop(i, None)
        for s, f in feats.items():
            if s != stage:
                self.kept[(i, s)] = f
        return feats[stage]
