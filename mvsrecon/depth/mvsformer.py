"""The MVSFormer network behind the depth-estimator interface.

Wraps :class:`mvsrecon.model.MVSFormer`'s streaming ``infer``. ``prefetch`` (run by the
executor's loader thread, ahead of the view) resizes each source to the reference's size, K
scaled with it, and on CUDA copies the images into pinned memory. ``estimate`` then plans the
view's memory (:mod:`.memory`: each source's features computed once when they fit, else
streamed), puts the images on the device once (uint8) and normalises each source when the
network asks for it. Depth is the temperature soft-argmax of the last stage; confidence is the
mean of the four stages' winning-hypothesis probabilities (the official
``photometric_confidence`` used with ``--combine_conf``), so ``--conf 0.5`` has the meaning the
MVSFormer authors give it.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch

from ..errors import EstimationError, InputError
from ..geometry.warp import resize_intrinsics
from .base import DepthResult, ViewData
from .memory import plan_view

PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
"""``--precision`` -> autocast dtype (None: no autocast)."""


def resolve_precision(precision: str, device: torch.device) -> str:
    """``auto`` -> fp32 on the CPU; on CUDA fp16, which keeps the parity cases within the tolerance
    of bench/README.md (bf16 does not) at the tensor cores' speed; the others as given."""
    precision = (precision or "auto").lower()
    if precision == "auto":
        return "fp16" if device.type == "cuda" else "fp32"
    if precision not in PRECISIONS:
        raise InputError(f"unknown precision {precision!r}", fix="use auto, fp32, bf16 or fp16")
    return precision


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


@dataclass
class PinnedView(ViewData):
    """A view whose image also sits in page-locked host memory, for an asynchronous copy to the GPU."""

    pinned: torch.Tensor | None = None
    """(H,W,3) uint8 pinned copy of ``image``."""


def _pin(view: ViewData) -> PinnedView:
    image = np.ascontiguousarray(view.image)
    if not image.flags.writeable:  # torch refuses read-only arrays (e.g. memory-mapped images)
        image = image.copy()
    return PinnedView(image=view.image, K=view.K, T=view.T, name=view.name,
                      pinned=torch.from_numpy(image).pin_memory())


class _NetworkSources(Sequence):
    """``sources[i]`` -> (normalised image (1,3,H,W), projection (1,2,4,4)), normalised on access.

    On CUDA every image and projection is copied to the device when this is built, once per view
    (each host-to-device copy of pageable memory waits for the queued work, so none happens
    mid-view); on the CPU each image is read from its host array (resized first if it is not the
    reference's size), and a lazy ``sources`` is indexed only when the network asks.
    """

    def __init__(self, sources: Sequence[ViewData], width: int, height: int, device: torch.device):
        self.sources, self.width, self.height, self.device = sources, width, height, device
        self.projs: list[torch.Tensor | None] = [None] * len(sources)
        self.uploaded = [_upload(v, width, height, device) for v in sources] if device.type == "cuda" else None

    def __len__(self) -> int:
        return len(self.sources)

    def __getitem__(self, i: int):  # type: ignore[override]
        from ..model import make_proj, normalize_image

        if self.uploaded is not None:
            image, proj = self.uploaded[i]
        else:
            view = self.sources[i]
            image, K = resize_view(view, self.width, self.height)
            if self.projs[i] is None:
                self.projs[i] = make_proj(K, view.T, self.device)
            proj = self.projs[i]
        return normalize_image(image, self.device), proj


def _upload(view: ViewData, width: int, height: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(image (height,width,3) uint8, projection (1,2,4,4)) of ``view`` on ``device``; the image is
    copied from its pinned copy when it has one (asynchronously)."""
    from ..model import make_proj

    pinned = getattr(view, "pinned", None)
    if pinned is not None and (view.width, view.height) == (width, height):
        return pinned.to(device, non_blocking=True), make_proj(view.K, view.T, device)
    image, K = resize_view(view, width, height)
    return torch.from_numpy(np.ascontiguousarray(image)).to(device), make_proj(K, view.T, device)


class MVSFormerEstimator:
    """Depth from a loaded MVSFormer network (see :func:`mvsrecon.model.weights.load_mvsformer`);
    ``temperatures`` default to the variant's (``Variant.temperatures``, the paper's).

    ``precision`` is auto, fp32, bf16 or fp16 (see :func:`resolve_precision`); ``memory_budget``
    (bytes) replaces the device's free memory in each view's plan (see :mod:`.memory`).
    """

    def __init__(self, model: torch.nn.Module, variant: str, *, weights_sha256: str | None = None,
                 device: str | torch.device = "cpu", temperatures: Sequence[float] | None = None,
                 precision: str = "auto", memory_budget: int | None = None):
        self.model = model.eval()
        self.name = variant
        self.weights_sha256 = weights_sha256
        self.device = torch.device(device)
        self.temperatures = tuple(float(t) for t in temperatures or model.config.temperatures)
        if len(self.temperatures) != len(model.config.num_hypotheses):
            raise EstimationError(f"need {len(model.config.num_hypotheses)} temperatures, got {len(self.temperatures)}")
        self.precision = resolve_precision(precision, self.device)
        self.memory_budget = memory_budget

    def settings(self) -> dict[str, Any]:
        return {"estimator": self.name, "weights_sha256": self.weights_sha256,
                "temperatures": list(self.temperatures), "precision": self.precision}

    def prefetch(self, ref: ViewData, sources: Sequence[ViewData]) -> tuple[ViewData, list[ViewData]]:
        """The view's images as :meth:`estimate` wants them, prepared off its path (the executor's
        loader thread): sources at the reference's size, and pinned on CUDA."""
        fitted = []
        for view in sources:
            image, K = resize_view(view, ref.width, ref.height)
            fitted.append(ViewData(image=image, K=K, T=view.T, name=view.name))
        if self.device.type != "cuda":
            return ref, fitted
        return _pin(ref), [_pin(v) for v in fitted]

    def estimate(self, ref: ViewData, sources: Sequence[ViewData],
                 depth_range: tuple[float, float]) -> DepthResult:
        near, far = (float(d) for d in depth_range)
        if not (np.isfinite(near) and np.isfinite(far)) or near <= 0 or far <= near:
            raise EstimationError(f"invalid depth range {near:.4g}..{far:.4g} for view {ref.name!r}",
                                  fix="need 0 < near < far; rerun scene preparation")
        if len(sources) == 0:
            raise EstimationError(f"view {ref.name!r} has no source views")
        t0 = time.perf_counter()
        plan = plan_view(self.name, ref.height, ref.width, len(sources), self.device, self.memory_budget, ref.name)
        policy, out = plan.policy, None
        while out is None:
            try:
                out = self._infer(ref, sources, near, far, policy)
            except torch.OutOfMemoryError as e:  # the plan was wrong: stream, else give up on this view only
                if policy == "recompute":
                    raise EstimationError(f"out of memory on {self.device} for view {ref.name!r} at "
                                          f"{ref.width}x{ref.height} with {len(sources)} sources ({e})",
                                          fix="use a smaller --max-size or fewer sources (--num-src)") from None
            if out is None:  # outside the except block, so the failed attempt's tensors are released
                policy = "recompute"
                if self.device.type == "cuda":
                    torch.cuda.empty_cache()
        depth = out["refined_depth"][0].float().cpu().numpy()
        conf = out["photometric_confidence"][0].float().cpu().numpy()
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
        info = {"seconds": round(time.perf_counter() - t0, 3), "sources": len(sources), "source_features": policy,
                "precision": self.precision, "predicted_mb": round(plan.predicted / 2 ** 20),
                "free_mb": round(plan.free / 2 ** 20)}
        return DepthResult(depth=depth, confidence=np.clip(conf, 0, 1).astype(np.float32), normal=None, info=info)

    def _infer(self, ref: ViewData, sources: Sequence[ViewData], near: float, far: float,
               policy: str) -> dict[str, Any]:
        from ..model import make_proj, normalize_image

        with torch.inference_mode():
            if self.device.type == "cuda":
                ref_image, ref_proj = _upload(ref, ref.width, ref.height, self.device)
            else:
                ref_image, ref_proj = ref.image, make_proj(ref.K, ref.T, self.device)
            return self.model.infer(
                normalize_image(ref_image, self.device), ref_proj,
                _NetworkSources(sources, ref.width, ref.height, self.device), near, far,
                tmp=list(self.temperatures), source_features=policy, autocast_dtype=PRECISIONS[self.precision])
