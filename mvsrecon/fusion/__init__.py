"""Depth-map fusion: consistency checking and point fusion (``run_fusion``)."""
from .core import fuse_scene
from .output import read_vis, vis_path, write_fused, write_vis
from .stage import STAGE, default_output, run_fusion
from .types import FusedPoints, FusionConfig, FusionSummary
from .voxel import voxel_merge

__all__ = ["FusedPoints", "FusionConfig", "FusionSummary", "STAGE", "default_output", "fuse_scene", "read_vis",
           "run_fusion", "vis_path", "voxel_merge", "write_fused", "write_vis"]
