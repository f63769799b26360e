"""Fusion's types: its options, the fused cloud, what a run did, the marks kept across references."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..scene.model import Scene

MARK_SLACK = 1e-3
"""px: a pixel at exactly ``mark_radius`` from a read position (common: the slow read path
lands on pixel centres) is not consumed, whatever the rounding of float32 or float64 says."""


@dataclass
class FusedPoints:
    """A fused cloud; P points, V visibility entries."""

    xyz: np.ndarray
    """(P,3) float32 world coordinates."""
    rgb: np.ndarray
    """(P,3) uint8 colours (mean over the views a point was fused from)."""
    normals: np.ndarray | None
    """(P,3) float32 unit normals in world coordinates, or None when the workspace has no normal maps."""
    confidence: np.ndarray
    """(P,) float32 mean confidence over the views a point was fused from."""
    vis_counts: np.ndarray
    """(P,) uint32 number of views a point was fused from (the reference and the agreeing sources)."""
    vis_indices: np.ndarray
    """(V,) uint32 those views' indices into ``Scene.views``, point after point (V = vis_counts.sum())."""
    origin: np.ndarray | None = None
    """(P,2) int64 (reference view index, flat pixel index y * W + x) each point was made from;
    None after voxel merging."""

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @classmethod
    def concatenate(cls, parts: list["FusedPoints"], with_normals: bool) -> "FusedPoints":
        """The parts in order, as one cloud (no parts: an empty one)."""
        if not parts:
            return cls(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8),
                       np.zeros((0, 3), np.float32) if with_normals else None, np.zeros(0, np.float32),
                       np.zeros(0, np.uint32), np.zeros(0, np.uint32), np.zeros((0, 2), np.int64))

        def cat(name):  # into np.zeros, not np.concatenate's np.empty: see ViewBank for why
            arrays = [getattr(p, name) for p in parts]
            out = np.zeros((sum(a.shape[0] for a in arrays), *arrays[0].shape[1:]), arrays[0].dtype)
            return np.concatenate(arrays, out=out)

        origin = cat("origin") if all(p.origin is not None for p in parts) else None
        return cls(cat("xyz"), cat("rgb"), cat("normals") if with_normals else None, cat("confidence"),
                   cat("vis_counts"), cat("vis_indices"), origin)


@dataclass
class FusionSummary:
    """What a fusion run did (pixel counts are over all reference views)."""

    views: int = 0
    """Reference views fused."""
    views_without_depth: int = 0
    pixels: int = 0
    """Reference pixels with a depth."""
    low_confidence: int = 0
    """... of which below ``conf``."""
    already_fused: int = 0
    """... of which already fused into a point of an earlier reference."""
    inconsistent: int = 0
    """... of which failed the consistency check."""
    kept: int = 0
    """... of which became points."""
    points: int = 0
    """Points written (after voxel merging)."""
    seconds: float = 0.0
    device: str = "cpu"
    backend: str = "kernels"
    """What did the work: 'kernels' (compiled CPU kernels) or 'torch' (tensor operations on ``device``)."""
    peak_cache_bytes: int = 0
    num_src: int = 0
    """Most source views a reference was checked against (fewer than asked when the ranked lists are shorter)."""
    fewest_sources: int = 0
    short_views: int = 0
    """References checked against fewer sources than the workspace's views allow (shorter ranked lists)."""
    warnings: list[str] = field(default_factory=list)
    reused: bool = False
    """run_fusion found the cloud already made with these options (the marker's summary, returned)."""



class FusedPixels:
    """1 bit per pixel of each view not yet used as reference: set when the pixel was fused."""

    def __init__(self, scene: Scene):
        self._shape = {i: (v.height, v.width) for i, v in enumerate(scene.views)}
        self._bits: dict[int, np.ndarray] = {}
        self._done: set[int] = set()

    def alive(self, index: int) -> bool:
        return index not in self._done

    def get(self, index: int) -> np.ndarray:
        """(H,W) bool mask of the fused pixels of view ``index``."""
        h, w = self._shape[index]
        if index not in self._bits:
            return np.zeros((h, w), bool)
        return np.unpackbits(self._bits[index], count=h * w).astype(bool).reshape(h, w)

    def mark(self, index: int, flat: np.ndarray) -> None:
        """Set the bits of the flat pixel indices ``flat`` (M,) of view ``index``."""
        if not self.alive(index) or flat.size == 0:
            return
        from .kernels import set_bits

        if index not in self._bits:
            h, w = self._shape[index]
            self._bits[index] = np.zeros((h * w + 7) // 8, np.uint8)
        set_bits(self._bits[index], np.ascontiguousarray(flat, dtype=np.int64))

    def merge(self, index: int, mask: np.ndarray) -> None:
        """Set the pixels where ``mask`` (H*W,) uint8 or bool is non-zero."""
        if not self.alive(index) or not mask.any():
            return
        packed = np.packbits(mask.astype(bool, copy=False))
        if index in self._bits:
            np.bitwise_or(self._bits[index], packed, out=self._bits[index])
        else:
            self._bits[index] = packed

    def drop(self, index: int) -> None:
        self._bits.pop(index, None)
        self._done.add(index)
