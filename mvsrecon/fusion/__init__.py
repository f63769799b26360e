"""Depth-map fusion: consistency checking and point fusion (``run_fusion``).

The names below load their modules on first use, so that importing ``mvsrecon.fusion.config``
(the command line does, to build its options) does not import torch.
"""
from __future__ import annotations

import importlib

_NAMES = {"fuse_scene": "core", "write_fused": "output", "STAGE": "stage", "default_output": "stage",
          "run_fusion": "stage", "FusedPoints": "types", "FusionSummary": "types", "FusionConfig": "config",
          "voxel_merge": "voxel"}


def __getattr__(name: str):
    if name in _NAMES:
        return getattr(importlib.import_module(f".{_NAMES[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = sorted(_NAMES)
