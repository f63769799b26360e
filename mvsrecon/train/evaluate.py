"""Depth error of a model on a training set's views (validation; the official trainer's per-epoch check).

Every sample's reference is estimated from its first ``num_src`` ranked sources at the
images' own resolution (no crop, no augmentation) with the inference path
(``MVSFormer.infer``: eval mode, the variant's test temperatures), and compared with the GT
depth where it is valid (``mvsrecon.eval.metrics``: abs_rel, mae, rmse, within_rel_T).
"""
from __future__ import annotations

import numpy as np
import torch

from ..eval.metrics import add_sums, depth_error_sums, finish_depth_metrics
from ..model import make_proj, normalize_image
from ..utils.device import resolve_device
from .datasets import TrainingSet


@torch.no_grad()
def evaluate_depth(model: torch.nn.Module, ds: TrainingSet, *, num_src: int = 2, max_samples: int | None = None,
                   rel_thresholds: tuple[float, ...] = (0.02, 0.05, 0.1), device: str | torch.device = "cpu"
                   ) -> dict[str, float | None]:
    """Metrics over the first ``max_samples`` samples (all by default); the model is left in its mode."""
    device = resolve_device(device)
    was_training = model.training
    model.eval()
    sums = []
    try:
        for ref in ds.samples[:max_samples]:
            views = [ref.ref] + [ref.sources[i % len(ref.sources)] for i in range(num_src)]
            data = [ds.read_view(ref, v, with_depth=i == 0) for i, v in enumerate(views)]
            inputs = [(normalize_image(np.array(d.image), device), make_proj(d.K, d.T, device)) for d in data]
            near, far = ds.depth_range(ref)
            out = model.infer(inputs[0][0], inputs[0][1], inputs[1:], near, far)
            pred = out["refined_depth"][0].float().cpu().numpy()
            gt = np.where(data[0].mask, data[0].depth, 0.0)
            sums.append(depth_error_sums(pred, gt, rel_thresholds=rel_thresholds))
    finally:
        model.train(was_training)
    return finish_depth_metrics(add_sums(sums))
