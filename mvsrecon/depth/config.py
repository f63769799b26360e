"""The depth stage's options (torch-free, so the command line can build its options from them)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class DepthConfig:
    """Options of the depth stage that determine its outputs (hashed into stage.json)."""

    estimator: str = "auto"
    """Depth estimator: auto (MVSFormer when weights are installed, else planesweep),
    mvsformer, mvsformer-p or planesweep."""
    num_src: int = 10
    """Number of ranked source views per reference view."""
    max_size: int | None = None
    """Cap on the longer image side (K scaled with it); None = native resolution."""
