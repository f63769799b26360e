"""Depth-map fusion: consistency checking and point fusion (``run_fusion``)."""
from .core import FusedPoints, FusionConfig, FusionSummary, fuse_scene, voxel_merge
from .output import write_fused
from .stage import STAGE, default_output, run_fusion

__all__ = ["FusedPoints", "FusionConfig", "FusionSummary", "STAGE", "default_output", "fuse_scene", "run_fusion",
           "voxel_merge", "write_fused"]
