"""Reconstruction quality on rendered scenes with exact ground truth.

The plane sweep with the depth stage's defaults (``mvsrecon run``) on a scene's true cameras,
fused with the fusion defaults (``mvsrecon fuse --conf 0.5``), scored as ``mvsrecon eval
points`` scores it (tau = 1 % of the scene extent; recall also over the surface that at least two
cameras see, ``--min-views 2``), and the same fusion on the scene's exact GT depth: the ceiling.
Each threshold sits a little below what was measured on these fixed seeds (given beside it);
bench/completeness.py measures the full set (three kinds, three seeds, 640x480) and where the
recall goes (bench/README.md). The fast test uses a smaller scene (6 views, 320x240); the full
size, one seed per kind, is marked slow.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from mvsrecon.depth.planesweep import PlaneSweepEstimator
from mvsrecon.depth.stage import DepthConfig, run_depth
from mvsrecon.depth.workspace import load
from mvsrecon.eval import distance_metrics, load_ground_truth, point_distances
from mvsrecon.fusion import FusionConfig, fuse_scene
from mvsrecon.pipeline.infer import load_scene_for_depth
from mvsrecon.scene.prepare import PrepareConfig
from mvsrecon.synthetic import SyntheticConfig, run_synthetic
from mvsrecon.synthetic.gt_workspace import gt_depth_workspace


@dataclass
class Scores:
    f: float
    """F-score at tau = 1 % of the extent."""
    precision: float
    recall_two_views: float
    """Recall over the GT surface seen by at least two cameras."""


def _score(ws: Path, gt) -> Scores:
    points, _ = fuse_scene(FusionConfig(), load(ws), ws, device="cpu")
    tau = 0.01 * gt.extent
    acc, comp, _, _ = point_distances(points.xyz, gt, exact_within=2 * tau)
    m = distance_metrics(acc, comp, tau)
    _, comp2, _, _ = point_distances(points.xyz, gt, exact_within=2 * tau, min_views=2)
    return Scores(f=m["fscore"], precision=m["precision"], recall_two_views=float((comp2 < tau).mean()))


def _estimate_and_ceiling(root: Path, kind: str, seed: int, views: int, size: tuple[int, int]
                          ) -> tuple[Scores, Scores]:
    scene_dir = root / "scene"
    run_synthetic(SyntheticConfig(seed=seed, views=views, width=size[0], height=size[1], kind=kind), scene_dir)
    gt_depth_workspace(scene_dir, root / "exact")
    scene, _ = load_scene_for_depth(scene_dir, PrepareConfig())
    run_depth(DepthConfig(estimator="planesweep"), scene, root / "depth", estimator=PlaneSweepEstimator())
    gt = load_ground_truth(scene_dir / "gt")
    return _score(root / "depth", gt), _score(root / "exact", gt)


def test_the_defaults_on_a_small_rendered_scene(tmp_path):
    """objects, seed 0, 6 views, 320x240. Measured: F 0.794 (ceiling 0.924), precision 0.9985,
    recall over the surface two cameras see 0.825 (with one source's score averaged with another's
    and 7x7 windows, ALGORITHM_VERSION 2: F 0.749, recall 0.758; before the two-view fusion rule and
    the neighbour bands: F 0.590 (ceiling 0.777), recall 0.535)."""
    est, ceiling = _estimate_and_ceiling(tmp_path, "objects", 0, 6, (320, 240))
    assert est.f > 0.775 and est.precision > 0.995 and est.recall_two_views > 0.80
    assert est.f > 0.84 * ceiling.f


@pytest.mark.slow
@pytest.mark.parametrize("kind,f,ratio,recall_two_views", [
    ("objects", 0.915, 0.955, 0.96),  # measured F 0.928, ratio to the ceiling 0.964, recall 0.969
    ("room", 0.94, 0.98, 0.98),  # measured 0.951, 0.990, 0.986
    ("facade", 0.97, 0.985, 0.99),  # measured 0.980, 0.994, 0.998
])
def test_the_defaults_at_full_size(tmp_path, kind, f, ratio, recall_two_views):
    """Seed 0, 12 views, 640x480, as bench/completeness.py runs them (measured there, on its
    own sample of the surface); precision measured 0.9997-0.99996. About two minutes each on two busy cores."""
    est, ceiling = _estimate_and_ceiling(tmp_path, kind, 0, 12, (640, 480))
    assert est.f > f and est.f > ratio * ceiling.f
    assert est.precision > 0.999 and est.recall_two_views > recall_two_views
