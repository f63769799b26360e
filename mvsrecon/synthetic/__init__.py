"""Synthetic scenes with exact ground truth: the reference for every quality test.

``run_synthetic(SyntheticConfig(seed=0, views=10, width=320, height=240, kind="objects"), out)``
ray casts a deterministic, richly textured scene of analytic primitives (planes, boxes,
spheres, cylinders) into a workspace that later stages accept as it is (``images/``,
``sparse/``) plus the ground truth under ``gt/`` (depth, normals, mesh, scene.json). See
:mod:`mvsrecon.synthetic.workspace` for the layout.
"""
from .scene import build_scene
from .workspace import SyntheticConfig, SyntheticSummary, run_synthetic

__all__ = ["SyntheticConfig", "SyntheticSummary", "build_scene", "run_synthetic"]
