"""Depth estimators behind one interface (the MVSFormer network, classical plane sweep)."""
from .base import DepthEstimator, DepthResult, ViewData

__all__ = ["DepthEstimator", "DepthResult", "ViewData"]
