"""The MVSFormer network behind the depth-estimator interface.

Wraps :class:`mvsrecon.model.MVSFormer`'s streaming ``infer``: the reference is normalised
once, each source is normalised (and, if its size differs from the reference's, resized with
its K scaled) only when the network asks for it, so sources stream through memory one at a
time. Depth is the temperature soft-argmax of the last stage; confidence is the mean of the
four stages' winning-hypothesis probabilities (the official ``photometric_confidence`` used
with ``--combine_conf``), so ``--conf 0.5`` has the meaning the MVSFormer authors give it.
"""
from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np
import torch

from ..errors import EstimationError
from ..geometry.warp import resize_intrinsics
from .base import DepthResult, ViewData

def resize_view(view: ViewData, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(image (height,width,3) uint8, K (3,3)) of ``view`` resized to width x height.

    Pixel centres map as ``x -> s (x + 0.5) - 0.5`` (top-left pixel centre at 0).
    """
    import cv2

    if (view.width, view.height) == (width, height):
        return view.image, np.asarray(view.K, np.float64)
    sx = width / view.width
    K = resize_intrinsics(torch.from_numpy(np.asarray(view.K, np.float64)), (view.width, view.height),
                          (width, height)).numpy()
    interp = cv2.INTER_AREA if sx < 1 else cv2.INTER_LINEAR
    return cv2.resize(view.image, (width, height), interpolation=interp), K


class _NetworkSources(Sequence):
    """``sources[i]`` -> (normalised image (1,3,H,W), projection (1,2,4,4)), built on access."""

    def __init__(self, sources: Sequence[ViewData], width: int, height: int, device: torch.device):
        self.sources, self.width, self.height, self.device = sources, width, height, device

    def __len__(self) -> int:
        return len(self.sources)

    def __getitem__(self, i: int):  # type: ignore[override]
        from ..model import make_proj, normalize_image

        view = self.sources[i]
        image, K = resize_view(view, self.width, self.height)
        return normalize_image(image, self.device), make_proj(K, view.T, self.device)


class MVSFormerEstimator:
    """Depth from a loaded MVSFormer network (see :func:`mvsrecon.model.weights.load_mvsformer`);
    ``temperatures`` default to the variant's (``Variant.temperatures``, the paper's)."""

    def __init__(self, model: torch.nn.Module, variant: str, *, weights_sha256: str | None = None,
                 device: str | torch.device = "cpu", temperatures: Sequence[float] | None = None,
                 autocast: str | None = None, source_features: str = "recompute"):
        self.model = model.eval()
        self.name = variant
        self.weights_sha256 = weights_sha256
        self.device = torch.device(device)
        self.temperatures = tuple(float(t) for t in temperatures or model.config.temperatures)
        if len(self.temperatures) != len(model.config.num_hypotheses):
            raise EstimationError(f"need {len(model.config.num_hypotheses)} temperatures, got {len(self.temperatures)}")
        self.autocast = autocast
        self.source_features = source_features

    def settings(self) -> dict[str, Any]:
        return {"estimator": self.name, "weights_sha256": self.weights_sha256,
                "temperatures": list(self.temperatures), "autocast": self.autocast}

    def estimate(self, ref: ViewData, sources: Sequence[ViewData],
                 depth_range: tuple[float, float]) -> DepthResult:
        from ..model import make_proj, normalize_image

        near, far = (float(d) for d in depth_range)
        if not (np.isfinite(near) and np.isfinite(far)) or near <= 0 or far <= near:
            raise EstimationError(f"invalid depth range {near:.4g}..{far:.4g} for view {ref.name!r}",
                                  fix="need 0 < near < far; rerun scene preparation")
        if len(sources) == 0:
            raise EstimationError(f"view {ref.name!r} has no source views")
        t0 = time.perf_counter()
        dtype = {"bf16": torch.bfloat16, "bfloat16": torch.bfloat16, "fp16": torch.float16,
                 "float16": torch.float16}.get(self.autocast or "", None)
        with torch.inference_mode():
            out = self.model.infer(
                normalize_image(ref.image, self.device), make_proj(ref.K, ref.T, self.device),
                _NetworkSources(sources, ref.width, ref.height, self.device), near, far,
                tmp=list(self.temperatures), source_features=self.source_features, autocast_dtype=dtype)
        depth = out["refined_depth"][0].float().cpu().numpy()
        conf = out["photometric_confidence"][0].float().cpu().numpy()
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
        return DepthResult(depth=depth, confidence=np.clip(conf, 0, 1).astype(np.float32), normal=None,
                           info={"seconds": round(time.perf_counter() - t0, 3), "sources": len(sources)})
