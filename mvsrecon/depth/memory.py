"""Memory planning for one MVSFormer view: its predicted peak, the free memory, the policy to run.

The peak of a forward above what the process held before it is, at padded pixel count P (both
sides rounded up to ``PAD_MULTIPLE``) and S sources, ``base + P * (per_pixel + S * per_pixel_source)``:
every buffer is per pixel or bounded (attention and correlation run in chunks). ``per_pixel_source``
depends on how source features are kept between cascade stages (:mod:`mvsrecon.model.sources`):
``cache`` holds every source's stage 2-4 features, ``recompute`` only its ViT map. On the CPU,
glibc keeps freed blocks below its mmap threshold (at most 32 MB) in its heap, which adds
``min(P * heap_per_pixel, heap_cap)``; on CUDA the view's uint8 images are on the device too.

Before a view, :func:`plan_view` takes the first policy whose prediction fits the free memory:
``cache`` (each source's features computed once), then ``recompute`` (streaming); if neither
fits it raises an :class:`~mvsrecon.errors.EstimationError` naming the largest size that does,
so a run never starts a forward that cannot finish. The CPU streams unless it is given a budget:
there an overrun is the kernel's OOM killer, not an exception, and RAM is shared with everything
else on the machine.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass

import torch

from ..errors import EstimationError
from ..model.mvsformer import PAD_MULTIPLE

HEADROOM = 0.9
"""Share of the free memory a plan may use (allocator rounding, other processes)."""


@dataclass(frozen=True)
class PeakModel:
    """Peak bytes of one forward: ``base + P * (per_pixel + S * per_pixel_source)``, plus on the CPU
    ``min(P * heap_per_pixel, heap_cap)``."""

    base: float
    per_pixel: float
    per_pixel_source: float
    heap_per_pixel: float
    heap_cap: float


_MB = 2 ** 20
PEAK_MODELS: dict[tuple[str, str], PeakModel] = {
    # (variant, policy): fitted to bench/model_forward.py's forward_mb on the CPU, 256x320 to 2048x2560,
    # 2 and 8 sources (bench/README.md); every fitted point within 8 %. Not yet checked on CUDA
    # (bench/gpu_check.sh prints the prediction beside the allocator's peak).
    ("mvsformer", "recompute"): PeakModel(0 * _MB, 652, 15.0, 340, 180 * _MB),
    ("mvsformer", "cache"): PeakModel(-5 * _MB, 545, 56.5, 490, 230 * _MB),
    ("mvsformer-p", "recompute"): PeakModel(11 * _MB, 589, 24.3, 330, 220 * _MB),
    ("mvsformer-p", "cache"): PeakModel(9 * _MB, 428, 52.3, 420, 340 * _MB),
}
POLICIES = ("cache", "recompute")
"""The planner's policies, fastest first."""


def padded_pixels(height: int, width: int) -> int:
    """Pixels of the padded grid the network runs on."""
    return (-(-height // PAD_MULTIPLE) * PAD_MULTIPLE) * (-(-width // PAD_MULTIPLE) * PAD_MULTIPLE)


def network_peak(variant: str, height: int, width: int, num_src: int, policy: str = "recompute") -> int:
    """Peak bytes of the tensors of one forward at ``height`` x ``width`` with ``num_src`` sources,
    whatever the allocator keeps besides: ``base + P * (per_pixel + num_src * per_pixel_source)``."""
    m = PEAK_MODELS[(variant, policy)]
    return int(m.base + padded_pixels(height, width) * (m.per_pixel + num_src * m.per_pixel_source))


def predict_peak(variant: str, height: int, width: int, num_src: int, policy: str = "recompute",
                 device_type: str = "cpu") -> int:
    """Predicted peak bytes of one forward of ``variant`` on a ``device_type`` device: the network's
    (:func:`network_peak`) plus glibc's heap on the CPU, plus the view's uint8 images on CUDA."""
    peak = network_peak(variant, height, width, num_src, policy)
    if device_type == "cpu":
        m = PEAK_MODELS[(variant, policy)]
        return int(peak + min(padded_pixels(height, width) * m.heap_per_pixel, m.heap_cap))
    return peak + (num_src + 1) * 3 * height * width  # the images, uploaded once per view


def free_memory(device: torch.device | str) -> int:
    """Bytes a forward on ``device`` can still get: CUDA's free memory plus what torch's allocator
    holds unused; on the CPU, the kernel's MemAvailable (elsewhere: the free physical pages)."""
    device = torch.device(device)
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return int(free + torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device))
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def largest_size(variant: str, height: int, width: int, num_src: int, policy: str, budget: int,
                 device_type: str = "cpu") -> tuple[int, int] | None:
    """The largest (height, width) of the same aspect whose prediction fits ``budget`` bytes, or None."""
    scale = min(1.0, math.sqrt(max(0.0, budget) / max(1, predict_peak(variant, height, width, num_src, policy,
                                                                       device_type))))
    while scale > 0:
        h, w = max(1, int(height * scale)), max(1, int(width * scale))
        if predict_peak(variant, h, w, num_src, policy, device_type) <= budget:
            return h, w
        if h == 1 and w == 1:
            return None
        scale *= 0.98
    return None


@dataclass(frozen=True)
class Plan:
    """How one view runs: its source-feature ``policy``, the ``predicted`` peak and the ``free`` memory (bytes)."""

    policy: str
    predicted: int
    free: int


def plan_view(variant: str, height: int, width: int, num_src: int, device: torch.device | str,
              budget: int | None = None, name: str = "") -> Plan:
    """The fastest policy whose predicted peak fits ``budget`` bytes (default: the free memory of
    ``device``; the CPU then streams), else an EstimationError naming the largest size that fits."""
    device = torch.device(device)
    free = free_memory(device) if budget is None else int(budget)
    usable = int(free * HEADROOM)
    policies = POLICIES if device.type == "cuda" or budget is not None else ("recompute",)
    for policy in policies:
        predicted = predict_peak(variant, height, width, num_src, policy, device.type)
        if predicted <= usable:
            return Plan(policy, predicted, free)
    fits = largest_size(variant, height, width, num_src, "recompute", usable, device.type)
    what = f"view {name!r}" if name else "the view"
    need = f"about {predicted / 2 ** 30:.1f} GiB, {free / 2 ** 30:.1f} GiB free on {device}"
    if fits is None:
        raise EstimationError(f"{what} at {width}x{height} with {num_src} sources needs {need}; no size fits",
                              fix="free memory on the device, or use fewer sources (--num-src)")
    h, w = fits
    raise EstimationError(f"{what} at {width}x{height} with {num_src} sources needs {need}; the largest size "
                          f"that fits is {w}x{h}",
                          fix=f"use --max-size {max(w, h)}, fewer sources (--num-src) or a device with more memory")
