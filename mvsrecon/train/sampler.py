"""Multi-scale batch plan: which samples, at which size, in how many sub-batches, for every step.

The plan is a pure function of (seed, step): epoch e = step // steps_per_epoch shuffles the
samples with ``default_rng([seed, e])`` and cuts the permutation into batches of
``batch_size`` (an incomplete last batch is dropped); the batch's size comes either from a
random draw (``order="random"``, ``default_rng([seed, e, i, 1])``) or from walking the size
table (``order="cycle"``: batch i of each epoch takes ``sizes[i % len(sizes)]``, as the
official loader does with its largest-first table). The sub-batch (samples per forward,
accumulated into one optimiser step) comes from the height table. Because nothing is
stateful, a resumed run only needs its step count to continue exactly.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .config import ScaleConfig


@dataclass(frozen=True)
class BatchPlan:
    """One optimiser step's batch."""

    step: int
    epoch: int
    """0-based epoch."""
    index: int
    """Batch index within the epoch."""
    samples: tuple[int, ...]
    """Dataset sample indices (``batch_size`` of them)."""
    size: tuple[int, int]
    """(H, W) of every image of the batch."""
    sub_batch: int
    """Samples per forward pass; ``batch_size // sub_batch`` passes accumulate into the step."""

    def rng(self, slot: int, seed: int) -> np.random.Generator:
        """The generator of sample slot ``slot`` (crops, sources, augmentation)."""
        return np.random.default_rng([seed, self.epoch, self.index, slot, 2])


def candidate_sizes(min_long: int, max_long: int, min_aspect: float, max_aspect: float,
                    multiple: int = 64) -> list[tuple[int, int]]:
    """Every (H, W), both multiples of ``multiple``, with W in [min_long, max_long] and
    H/W in [min_aspect, max_aspect] (small tolerance), smallest first."""
    sizes = []
    for w in range(-(-min_long // multiple) * multiple, max_long + 1, multiple):
        for h in range(multiple, w + 1, multiple):
            if min_aspect - 1e-6 <= h / w <= max_aspect + 1e-6:
                sizes.append((h, w))
    return sorted(sizes, key=lambda s: (s[0] * s[1], s))


def sub_batch_for(height: int, table: dict[str, int]) -> int:
    """The entry of the largest height <= ``height`` (the smallest entry below them all)."""
    keys = sorted(int(k) for k in table)
    chosen = keys[0]
    for k in keys:
        if k <= height:
            chosen = k
    return int(table[str(chosen)])


class MultiScaleSampler:
    """``plan(step) -> BatchPlan`` for a dataset of ``num_samples`` samples."""

    def __init__(self, num_samples: int, conf: ScaleConfig, seed: int):
        self.conf, self.seed = conf, int(seed)
        if conf.sizes:
            sizes = [tuple(int(v) for v in s) for s in conf.sizes]
        else:
            sizes = candidate_sizes(conf.min_long, conf.max_long, conf.min_aspect, conf.max_aspect, conf.multiple)
        bad = [s for s in sizes if len(s) != 2 or s[0] % conf.multiple or s[1] % conf.multiple or min(s) <= 0]
        if bad:
            raise InputError(f"training sizes must be (H, W) multiples of {conf.multiple}: {bad[:4]}",
                             fix="use sizes like [512, 640]; the network needs multiples of 64")
        if not sizes:
            raise InputError("no training size satisfies the scale options",
                             fix="widen scales.min_long/max_long or scales.min_aspect/max_aspect")
        self.sizes: list[tuple[int, int]] = sizes
        self.batch_size = conf.batch_size
        self.num_samples = int(num_samples)
        self.steps_per_epoch = self.num_samples // self.batch_size
        if self.steps_per_epoch < 1:
            raise InputError(f"the dataset has {num_samples} samples, fewer than one batch of {self.batch_size}",
                             fix="lower scales.batch_size or add scans")
        for h, _ in sizes:
            n = sub_batch_for(h, conf.sub_batch)
            if self.batch_size % n:
                raise InputError(f"sub-batch {n} for height {h} does not divide batch_size {self.batch_size}")

    def _order(self, epoch: int) -> np.ndarray:
        return np.random.default_rng([self.seed, epoch]).permutation(self.num_samples)

    def plan(self, step: int) -> BatchPlan:
        epoch, index = divmod(int(step), self.steps_per_epoch)
        order = self._order(epoch)
        samples = tuple(int(i) for i in order[index * self.batch_size:(index + 1) * self.batch_size])
        if self.conf.order == "cycle":
            size = self.sizes[index % len(self.sizes)]
        else:
            size = self.sizes[int(np.random.default_rng([self.seed, epoch, index, 1]).integers(len(self.sizes)))]
        return BatchPlan(step=int(step), epoch=epoch, index=index, samples=samples, size=size,
                         sub_batch=sub_batch_for(size[0], self.conf.sub_batch))
