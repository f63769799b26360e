"""A depth workspace (:mod:`mvsrecon.depth.workspace`) made from a synthetic scene's ground truth.

Used by the fusion tests and ``bench/fusion.py``: it lets fusion run on exact depth maps, or on
exact maps plus relative Gaussian noise and a fraction of gross outliers, with the GT surface
to measure against. With ``colmap=True`` it also writes the COLMAP dense layout that
``pycolmap.stereo_fusion`` reads (``input_type="photometric"``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import WorkspaceError
from ..scene.model import Scene


def corrupt_depth(depth: np.ndarray, rng: np.random.Generator, *, noise: float = 0.0,
                  outliers: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth (H,W) with relative Gaussian noise (sigma ``noise``) and a fraction ``outliers`` of
    pixels scaled by a factor in [0.6, 0.93] or [1.07, 1.6].

    Returns (corrupted depth float32, relative error (H,W), outlier mask (H,W)); invalid pixels stay 0.
    """
    valid = depth > 0
    rel = rng.normal(0.0, noise, depth.shape) if noise > 0 else np.zeros(depth.shape)
    out = (rng.random(depth.shape) < outliers) & valid
    factor = np.where(rng.random(depth.shape) < 0.5, rng.uniform(0.6, 0.93, depth.shape),
                      rng.uniform(1.07, 1.6, depth.shape))
    rel = np.where(out, factor - 1.0, rel)
    noisy = np.where(valid, depth * (1.0 + rel), 0.0).astype(np.float32)
    return noisy, rel, out


def gt_depth_workspace(synthetic_dir: str | Path, out: str | Path, *, noise: float = 0.0, outliers: float = 0.0,
                       seed: int = 0, num_src: int = 10, colmap: bool = False) -> Scene:
    """Write a depth workspace under ``out`` from the synthetic scene in ``synthetic_dir``.

    Sources come from MVSNet view selection on the scene's sparse points (``num_src`` of them in
    COLMAP's ``patch-match.cfg``); confidences are 1 except at outliers (0.3, so ``--conf 0.5``
    would drop them: pass ``--conf 0`` to test the geometric checks alone). Returns the scene (as
    written to ``out/scene.json``).
    """
    from ..depth import workspace
    from ..io.colmap_dense import write_colmap_array
    from ..io.images import read_image
    from ..io.pfm import read_pfm, write_pfm
    from ..scene.io import load_scene
    from ..scene.prepare import PrepareConfig, prepare_scene

    src, out = Path(synthetic_dir), Path(out)
    if not (src / "gt" / "depth").is_dir() or not (src / "sparse").is_dir():
        raise WorkspaceError("not a synthetic scene (no gt/depth or sparse/)", src,
                             "make one with `mvsrecon synthetic OUT`")
    scene = load_scene(src / "sparse", image_dir=src / "images")
    prepare_scene(scene, PrepareConfig(num_src=num_src))
    rng = np.random.default_rng(seed)
    for v in scene.views:
        depth = read_pfm(src / "gt" / "depth" / f"{v.name}.pfm")
        n_world = read_pfm(src / "gt" / "normal" / f"{v.name}.pfm")
        noisy, _, is_out = corrupt_depth(depth, rng, noise=noise, outliers=outliers)
        conf = np.where(is_out, 0.3, 1.0).astype(np.float32)
        n_cam = (n_world.reshape(-1, 3) @ v.R.T).reshape(n_world.shape).astype(np.float32)
        n_cam[noisy <= 0] = 0
        paths = workspace.view_paths(out, v.name)
        write_pfm(paths["depth"], noisy)
        write_pfm(paths["confidence"], conf)
        write_pfm(paths["normal"], n_cam)
        if colmap:
            write_colmap_array(paths["colmap_depth"], noisy)
            write_colmap_array(paths["colmap_normal"], n_cam)
    if colmap:
        workspace.write_colmap_workspace(out, scene, [v.name for v in scene.views], num_src,
                                         lambda k: read_image(scene.views[k].image_path))
    workspace.write_scene(out, scene)
    return scene
