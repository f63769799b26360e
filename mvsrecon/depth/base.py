"""The depth-estimator interface that the pipeline and fusion see.

An estimator takes a reference view, its ranked source views and a depth range, and
returns depth, confidence and (optionally) normals at the reference's native resolution.
Sources come as a ``Sequence`` so that an estimator can stream over them (index them one
at a time, possibly more than once): the local executor passes them loaded ahead (a list),
others may pass a lazy sequence that loads each image on access, so an estimator should not
hold all source images at once unless it must.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence, runtime_checkable

import numpy as np


@dataclass
class ViewData:
    """One view as an estimator sees it."""

    image: np.ndarray
    """(H,W,3) uint8 RGB."""
    K: np.ndarray
    """(3,3) intrinsics for this image's resolution (top-left pixel centre at (0,0))."""
    T: np.ndarray
    """(4,4) world-to-camera pose."""
    name: str = ""

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])


@dataclass
class DepthResult:
    """An estimator's output for one reference view."""

    depth: np.ndarray
    """(H,W) float32 z-depth, 0 where invalid; never NaN or inf."""
    confidence: np.ndarray
    """(H,W) float32 in [0,1]; ``--conf 0.5`` in fusion means about the same for every estimator."""
    normal: np.ndarray | None = None
    """(H,W,3) float32 unit normals in the reference *camera* frame (COLMAP's convention), or None."""
    info: dict[str, Any] = field(default_factory=dict)
    """Free-form per-view facts worth recording (timings, sources used, ...)."""


@runtime_checkable
class DepthEstimator(Protocol):
    """What every depth estimator implements."""

    name: str
    """Short identifier recorded in outputs, e.g. ``"planesweep"`` or ``"mvsformer"``."""

    def settings(self) -> dict[str, Any]:
        """JSON-ready settings that determine the output (hashed into the stage config)."""
        ...

    def estimate(self, ref: ViewData, sources: Sequence[ViewData],
                 depth_range: tuple[float, float]) -> DepthResult:
        """Depth of ``ref`` from ``sources`` (best first) within ``depth_range`` = (near, far)."""
        ...
