"""Windowed zero-mean normalised cross-correlation with box filters, and a streaming best-k.

Everything here works on whole tensors (no per-pixel Python loops). Windows are
``(2r+1) x (2r+1)`` squares; near the image border they are cut to the part inside the image
(means divide by the number of pixels actually summed).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


def _box_sum_1d(x: torch.Tensor, radius: int, dim: int) -> torch.Tensor:
    """Sums over ``[i-r, i+r]`` along ``dim`` (zero outside): (...) -> same shape.

    One cumulative sum and one difference, whatever the radius. Inputs should be roughly
    zero-mean (as the centred grey images here are) to keep float32 round-off small.
    """
    n = x.shape[dim]
    pad = [0, 0] * (x.dim() - 1 - (dim % x.dim())) + [radius + 1, radius]
    c = torch.cumsum(F.pad(x, pad), dim=dim)  # ..., n+2r+1 along dim
    return c.narrow(dim, 2 * radius + 1, n) - c.narrow(dim, 0, n)


def box_counts(height: int, width: int, radius: int, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """(H,W) number of image pixels in each pixel's (2r+1)^2 window (fewer near the border)."""
    def counts(n: int) -> torch.Tensor:
        i = torch.arange(n, device=device)
        return ((i + radius).clamp(max=n - 1) - (i - radius).clamp(min=0) + 1).to(dtype)
    return counts(height)[:, None] * counts(width)[None, :]  # H,W


def box_mean(x: torch.Tensor, radius: int, counts: torch.Tensor | None = None) -> torch.Tensor:
    """Mean over each pixel's (2r+1)^2 window, restricted to the image: x (...,H,W) -> (...,H,W).

    ``counts`` (H,W) from :func:`box_counts` may be passed to save recomputing it.
    """
    H, W = x.shape[-2:]
    if counts is None:
        counts = box_counts(H, W, radius, dtype=x.dtype, device=x.device)
    s = _box_sum_1d(_box_sum_1d(x, radius, dim=-1), radius, dim=-2)  # ...,H,W
    return s.div_(counts)


@dataclass
class RefWindows:
    """Window statistics of the reference image, computed once per scale."""

    image: torch.Tensor
    """(H,W) centred grey reference."""
    mean: torch.Tensor
    """(H,W) window mean."""
    inv_std: torch.Tensor
    """(H,W) 1 / window standard deviation (0 where the window is flat)."""
    std: torch.Tensor
    """(H,W) window standard deviation."""
    counts: torch.Tensor
    """(H,W) pixels per window."""
    radius: int


def reference_windows(image: torch.Tensor, radius: int, min_std: float) -> RefWindows:
    """Window statistics of a grey reference image (H,W); windows with a standard deviation
    below ``min_std`` get ``inv_std = 0`` (so their NCC is 0: no texture, no evidence)."""
    H, W = image.shape
    counts = box_counts(H, W, radius, dtype=image.dtype, device=image.device)
    stats = box_mean(torch.stack([image, image * image]), radius, counts)  # 2,H,W
    mean = stats[0]
    std = (stats[1] - mean * mean).clamp(min=0).sqrt()  # H,W
    inv_std = torch.where(std > min_std, 1.0 / std.clamp(min=1e-12), torch.zeros_like(std))
    return RefWindows(image=image, mean=mean, inv_std=inv_std, std=std, counts=counts, radius=radius)


def ncc(ref: RefWindows, warped: torch.Tensor, min_std: float) -> torch.Tensor:
    """Zero-mean NCC between the reference and warped source images.

    ref: window statistics of the (H,W) reference; warped (D,H,W) source images warped into the
    reference (one per hypothesis) -> (D,H,W) NCC in [-1,1]; 0 where either window is flat
    (standard deviation below ``min_std``).
    """
    r = ref.radius
    stack = torch.stack([warped, warped * warped, warped * ref.image]) # 3,D,H,W
    m = box_mean(stack, r, ref.counts)  # 3,D,H,W
    mean_s, mean_ss, mean_rs = m[0], m[1], m[2]  # D,H,W each
    var_s = mean_ss.sub_(mean_s * mean_s)  # D,H,W
    cov = mean_rs.sub_(mean_s.mul_(ref.mean))  # D,H,W
    flat = var_s < min_std * min_std
    inv_std_s = var_s.clamp_(min=min_std * min_std).rsqrt_()  # D,H,W
    out = cov.mul_(inv_std_s).mul_(ref.inv_std).clamp_(-1.0, 1.0)  # D,H,W
    return out.masked_fill_(flat, 0.0)


def insert_best_k(best: torch.Tensor, value: torch.Tensor) -> None:
    """Merge one more source's scores into a running best-k, in place.

    best (k,...) sorted with the largest first; value (...) -> best holds the k largest of
    its old entries and ``value``, still sorted. 2k-1 elementwise max/min, no sort.
    """
    k = best.shape[0]
    v = value
    for i in range(k):
        if i == k - 1:
            torch.maximum(best[i], v, out=best[i])
        else:
            hi = torch.maximum(best[i], v)
            v = torch.minimum(best[i], v)
            best[i] = hi
