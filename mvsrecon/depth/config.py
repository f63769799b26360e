"""The depth stage's options (torch-free, so the command line can build and check its options)."""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import InputError
from ..utils.limits import INT32_MAX, MAX_SOURCES, check_int

ESTIMATORS = ("auto", "mvsformer", "mvsformer-p", "planesweep")
"""The names ``--estimator`` takes: auto, the MVSFormer variants (``model.variants.VARIANTS``,
which imports torch) and the weights-free plane sweep."""
MIN_SIZE = 64
"""Smallest ``--max-size``, the same floor as SfM's image sizes."""


@dataclass
class DepthConfig:
    """Options of the depth stage that determine its outputs (hashed into stage.json)."""

    estimator: str = "auto"
    """Depth estimator: auto (MVSFormer when weights are installed, else planesweep),
    mvsformer, mvsformer-p or planesweep."""
    num_src: int = 10
    """Best-ranked source views used per view (1 .. 1000): depth compares each view with them, fusion
    checks its pixels against them, scene preparation lists them and lends their sparse points to a
    view observing fewer than --min-points."""
    max_size: int | None = None
    """Cap on the longer image side in pixels (at least 64; K scaled with it); leave it out for
    native resolution."""

    def validate(self) -> None:
        """Raise InputError, naming the flag, for values no run can use."""
        if self.estimator.lower() not in ESTIMATORS:
            raise InputError(f"unknown --estimator {self.estimator!r}", fix=f"use one of: {', '.join(ESTIMATORS)}")
        check_int("--num-src", self.num_src, 1, MAX_SOURCES,
                  fix="each view needs source views to compare with; the default is 10")
        if self.max_size is not None and not MIN_SIZE <= self.max_size <= INT32_MAX:
            raise InputError(f"--max-size must be at least {MIN_SIZE} pixels, got {self.max_size}",
                             fix="it caps the longer image side; leave --max-size out for native resolution")
