"""From a batch plan to network-ready tensors: source choice, resize + crop, augmentation, stacking.

Per sample (official loaders): the sources are drawn at random from the first
``source_pool`` ranked ones (repeated cyclically when too few); every view is resized by
``resize_factor`` with its own random enlargement and randomly cropped to the batch size
(the reference re-crops until its 1/8 grid holds valid depth); the images are jittered with
one set of factors and normalised with the ImageNet statistics. All randomness comes from
the plan's per-sample generator, so a batch is a pure function of (seed, step).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .augment import apply_jitter, draw_jitter
from .config import AugmentConfig, DataConfig
from .crop import crop_view, resize_factor, resize_view, resized_size
from .datasets import SampleRef, TrainingSet
from .sampler import BatchPlan, MultiScaleSampler

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
NUM_STAGES = 4


def pick_sources(sources: tuple[int, ...], num: int, pool: int | None, rng: np.random.Generator) -> list[int]:
    """``num`` views drawn without replacement from the first ``pool`` ranked sources (cyclic repeats if short)."""
    if not sources:
        raise ValueError("a sample needs at least one source view")
    cand = list(sources[:pool] if pool else sources)
    cand = [cand[i] for i in rng.permutation(len(cand))]
    return [cand[i % len(cand)] for i in range(num)]


def load_sample(ds: TrainingSet, ref: SampleRef, size: tuple[int, int], rng: np.random.Generator,
                data: DataConfig, aug: AugmentConfig) -> dict[str, Any]:
    """One sample at crop ``size`` (H, W).

    Returns imgs (V,3,H,W) float32 normalised, proj (V,2,4,4) float32 [T, K] at the crop's
    resolution, depth (H,W) float32, mask (H,W) bool, depth_range (2,) float32.
    """
    pool = data.source_pool if data.source_pool is not None else ds.default_source_pool
    views = [ref.ref] + pick_sources(ref.sources, data.num_src, pool, rng)
    jitter = draw_jitter(aug, rng) if aug.enabled else None
    imgs, projs = [], []
    depth = mask = None
    for i, view in enumerate(views):
        vd = ds.read_view(ref, view, with_depth=i == 0)
        H, W = vd.image.shape[:2]
        scale = resize_factor(H, W, size, float(rng.uniform(*data.resize_range)), data.min_resize, data.max_resize)
        image, K, d, m = resize_view(vd.image, vd.K, resized_size(H, W, scale), vd.depth, vd.mask)
        h, w = image.shape[:2]
        for _ in range(max(1, data.crop_tries if i == 0 else 1)):
            y0, x0 = int(rng.integers(0, h - size[0] + 1)), int(rng.integers(0, w - size[1] + 1))
            if i > 0 or m[y0:y0 + size[0]:8, x0:x0 + size[1]:8].any():
                break
        image, K, d, m = crop_view(image, K, y0, x0, size, d, m)
        x = apply_jitter(image, jitter) if jitter is not None else image.astype(np.float32) / 255.0
        imgs.append(((x - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1))  # 3,H,W
        proj = np.zeros((2, 4, 4), dtype=np.float32)
        proj[0] = vd.T
        proj[1, :3, :3] = K
        projs.append(proj)
        if i == 0:
            depth, mask = d.astype(np.float32), m & (d > 0)
    return {"imgs": np.stack(imgs).astype(np.float32), "proj": np.stack(projs), "depth": depth,
            "mask": mask, "depth_range": np.asarray(ds.depth_range(ref), dtype=np.float32)}


def stage_projections(proj: torch.Tensor, num_stages: int = NUM_STAGES) -> dict[str, torch.Tensor]:
    """(B,V,2,4,4) at image resolution -> {"stage{s}": K rows 0-1 times 2^(s - num_stages)}."""
    out = {}
    for s in range(1, num_stages + 1):
        p = proj.clone()
        p[..., 1, :2, :] *= 2.0 ** (s - num_stages)
        out[f"stage{s}"] = p
    return out


def collate(samples: list[dict[str, Any]]) -> dict[str, torch.Tensor]:
    """Stack samples: imgs (B,V,3,H,W), proj (B,V,2,4,4), depth (B,H,W), mask (B,H,W), depth_range (B,2)."""
    return {k: torch.from_numpy(np.stack([s[k] for s in samples])) for k in samples[0]}


class BatchSource(torch.utils.data.Dataset):
    """``source[step]`` -> the collated batch of that step plus its plan (for a DataLoader with workers)."""

    def __init__(self, ds: TrainingSet, sampler: MultiScaleSampler, data: DataConfig, aug: AugmentConfig,
                 seed: int):
        self.ds, self.sampler, self.data, self.aug, self.seed = ds, sampler, data, aug, int(seed)

    def __len__(self) -> int:  # any step index is valid; the loop bounds it
        return 1 << 62

    def __getitem__(self, step: int) -> tuple[BatchPlan, dict[str, torch.Tensor]]:
        plan = self.sampler.plan(step)
        samples = [load_sample(self.ds, self.ds.samples[i], plan.size, plan.rng(slot, self.seed), self.data,
                               self.aug) for slot, i in enumerate(plan.samples)]
        return plan, collate(samples)
