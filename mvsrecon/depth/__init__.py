"""Depth estimators behind one interface (the MVSFormer network, classical plane sweep), the depth
stage that runs one over a scene (:mod:`.stage`) and the depth workspace it writes (:mod:`.workspace`)."""
from .base import DepthEstimator, DepthResult, ViewData

__all__ = ["DepthEstimator", "DepthResult", "ViewData"]
