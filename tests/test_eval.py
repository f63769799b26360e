"""Evaluation metrics on cases computed by hand."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mvsrecon.errors import InputError
from mvsrecon.eval import (depth_metrics, evaluate_depth, evaluate_points, mesh_distances, point_metrics,
                           sample_mesh)
from mvsrecon.eval.metrics import add_sums, depth_error_sums, finish_depth_metrics
from mvsrecon.io.pfm import write_pfm
from mvsrecon.io.ply import write_mesh_ply, write_ply

SQUARE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
SQUARE_F = np.array([[0, 1, 2], [0, 2, 3]])


def test_depth_metrics_by_hand():
    pred = np.array([[1.0, 2.2], [0.0, 4.0]])
    gt = np.array([[1.0, 2.0], [3.0, 0.0]])
    m = depth_metrics(pred, gt, abs_thresholds=(0.1, 0.5))
    # valid in both: (0,0) error 0 and (0,1) error 0.2 (10 %)
    assert m["abs_rel"] == pytest.approx(0.05)
    assert m["rmse"] == pytest.approx(math.sqrt(0.04 / 2))
    assert m["mae"] == pytest.approx(0.1)
    assert m["within_rel_0.01"] == 0.5 and m["within_rel_0.05"] == 0.5
    assert m["within_abs_0.1"] == 0.5 and m["within_abs_0.5"] == 1.0
    assert m["completeness"] == pytest.approx(2 / 3) and m["pixels"] == 2 and m["gt_pixels"] == 3


def test_depth_metrics_combine_per_pixel():
    a = depth_error_sums(np.array([[1.1]]), np.array([[1.0]]))  # rel 0.1
    b = depth_error_sums(np.array([[2.0, 2.0, 2.0]]), np.array([[2.0, 2.0, 2.0]]))  # rel 0
    m = finish_depth_metrics(add_sums([a, b]))
    assert m["abs_rel"] == pytest.approx(0.1 / 4) and m["pixels"] == 4
    empty = depth_metrics(np.zeros((2, 2)), np.ones((2, 2)))
    assert empty["abs_rel"] is None and empty["completeness"] == 0.0
    with pytest.raises(InputError, match="2x1 but ground truth is 2x2"):
        depth_metrics(np.ones((1, 2)), np.ones((2, 2)))


def test_point_metrics_by_hand():
    pred = np.array([[0, 0, 0], [1, 0, 0], [5, 0, 0]], float)
    gt = np.array([[0, 0, 0.1], [1, 0, 0]], float)
    m = point_metrics(pred, gt, tau=0.5)
    assert m["accuracy_mean"] == pytest.approx(4.1 / 3) and m["accuracy_median"] == pytest.approx(0.1)
    assert m["completeness_mean"] == pytest.approx(0.05) and m["completeness_median"] == pytest.approx(0.05)
    assert m["precision"] == pytest.approx(2 / 3) and m["recall"] == 1.0
    assert m["fscore"] == pytest.approx(0.8)
    assert m["overall"] == pytest.approx((4.1 / 3 + 0.05) / 2)
    # the bounding box drops the far point; max_dist drops it from the mean only
    box = point_metrics(pred, gt, tau=0.5, bbox=(-1, -1, -1, 2, 1, 1))
    assert box["points"] == 2 and box["precision"] == 1.0 and box["accuracy_mean"] == pytest.approx(0.05)
    capped = point_metrics(pred, gt, tau=0.5, max_dist=1.0)
    assert capped["accuracy_mean"] == pytest.approx(0.05) and capped["precision"] == pytest.approx(2 / 3)
    # an empty prediction scores zero, not an exception
    none = point_metrics(np.zeros((0, 3)), gt, tau=0.5)
    assert none["fscore"] == 0.0 and none["accuracy_mean"] is None


def test_sample_mesh_is_uniform_and_seeded():
    # two separate triangles of areas 1/2 (near the origin) and 3/2 (at x >= 10)
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [10, 0, 0], [13, 0, 0], [10, 1, 0]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    p = sample_mesh(v, f, 30000, seed=1)
    assert np.allclose(p[:, 2], 0)
    assert (p[:, 0] >= 10).mean() == pytest.approx(0.75, abs=0.01)
    far = p[p[:, 0] >= 10]  # inside the triangle x >= 10, y >= 0, (x - 10) / 3 + y <= 1
    assert far[:, 1].min() >= 0 and ((far[:, 0] - 10) / 3 + far[:, 1]).max() <= 1 + 1e-12
    # uniform inside: a third of a triangle's area lies below y = 1 - sqrt(2/3)
    assert (far[:, 1] < 1 - np.sqrt(2 / 3)).mean() == pytest.approx(1 / 3, abs=0.015)
    assert np.array_equal(p, sample_mesh(v, f, 30000, seed=1))
    q = sample_mesh(SQUARE_V, SQUARE_F, 40000, seed=2)
    assert q[:, 0].mean() == pytest.approx(0.5, abs=0.01) and (q[:, 1] < 0.25).mean() == pytest.approx(0.25, abs=0.01)


def test_mesh_distances_exact():
    d = mesh_distances(np.array([[0.5, 0.5, 2.0], [2.0, 0.5, 0.0], [0.2, 0.7, -0.3]]), SQUARE_V, SQUARE_F)
    assert d == pytest.approx([2.0, 1.0, 0.3], abs=1e-6)


def test_evaluate_points_against_mesh_and_synthetic_folder(tmp_path):
    gt_dir = tmp_path / "scene" / "gt"
    gt_dir.mkdir(parents=True)
    write_mesh_ply(gt_dir / "mesh.ply", SQUARE_V * 10, SQUARE_F)
    (gt_dir / "scene.json").write_text(json.dumps({"extent": 10.0}))
    # a cloud covering the left half of the square exactly, on a 0.05 grid, plus one point 1 above
    xs, ys = np.meshgrid(np.arange(0, 5.0001, 0.05), np.arange(0, 10.0001, 0.05))
    cloud = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], 1)
    cloud = np.vstack([cloud, [[2.0, 2.0, 1.0]]])
    write_ply(tmp_path / "cloud.ply", cloud)
    m = evaluate_points(tmp_path / "cloud.ply", tmp_path / "scene")  # the scene folder holding gt/
    assert m["tau"] == pytest.approx(0.1) and m["gt_kind"] == "synthetic"
    assert m["accuracy_to"] == "GT mesh surface (exact)"
    assert m["accuracy_median"] < 1e-6
    assert m["precision"] == pytest.approx(1 - 1 / len(cloud))
    assert m["recall"] == pytest.approx(0.5, abs=0.02)  # half the surface is covered
    assert m["gt_points"] >= len(cloud)  # sampled at least as densely as the cloud
    # a GT point cloud: distances to its points; bbox crops the prediction
    write_ply(tmp_path / "gt_pts.ply", cloud[:-1])
    m2 = evaluate_points(tmp_path / "cloud.ply", tmp_path / "gt_pts.ply", tau=0.5, bbox=(-1, -1, -1, 11, 11, 0.5))
    assert m2["precision"] == 1.0 and m2["recall"] == 1.0 and m2["gt_kind"] == "points"


def test_evaluate_depth_folders_matched_by_name(tmp_path):
    (tmp_path / "pred").mkdir()
    (tmp_path / "gt").mkdir()
    for name, scale in (("a.png", 1.0), ("b.png", 1.02)):
        write_pfm(tmp_path / "gt" / f"{name}.pfm", np.full((4, 5), 2.0, np.float32))
        write_pfm(tmp_path / "pred" / f"{name}.pfm", np.full((4, 5), 2.0 * scale, np.float32))
    write_pfm(tmp_path / "gt" / "c.png.pfm", np.ones((4, 5), np.float32))
    r = evaluate_depth(tmp_path / "pred", tmp_path / "gt", abs_thresholds=(0.01,))
    assert r["images"] == 2 and r["unmatched_gt"] == ["c.png"] and r["unmatched_pred"] == []
    assert r["overall"]["abs_rel"] == pytest.approx(0.01, rel=1e-5)
    assert r["overall"]["within_rel_0.01"] == 0.5 and r["overall"]["within_rel_0.05"] == 1.0
    assert [p["name"] for p in r["per_image"]] == ["a.png", "b.png"]
    write_pfm(tmp_path / "pred" / "b.png.pfm", np.ones((3, 5), np.float32))
    with pytest.raises(InputError, match="same size|5x3"):
        evaluate_depth(tmp_path / "pred", tmp_path / "gt")


def test_visible_mask_uses_gt_depth():
    from mvsrecon.eval.ground_truth import visible_mask

    # a camera 2 above the plane z = 0 looking down (x right, y down in the image = -y world)
    K = np.array([[10.0, 0, 4.5], [0, 10.0, 4.5], [0, 0, 1]])
    T = np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 2], [0, 0, 0, 1]])
    cam = {"name": "a", "K": K, "T": T, "width": 10, "height": 10}
    depth = np.full((10, 10), 2.0)
    pts = np.array([[0.1, 0.1, 0.0],    # on the plane, in view: seen
                    [0.1, 0.1, -0.5],   # behind the plane: hidden
                    [5.0, 0.0, 0.0],    # outside the image
                    [0.1, 0.1, 3.0]])   # behind the camera
    assert visible_mask(pts, [cam], lambda n: depth).tolist() == [True, False, False, False]


def test_visible_mask_counts_cameras_for_min_views():
    from mvsrecon.eval.ground_truth import visible_mask

    # two cameras 2 above the plane z = 0 looking down, the second shifted by 0.6 in x: with
    # f = 10 and 10 px images each sees |x - centre| <= 0.9, so x = 0.5 is seen by both and
    # x = -0.5 by the first only
    K = np.array([[10.0, 0, 4.5], [0, 10.0, 4.5], [0, 0, 1]])
    T0 = np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 2], [0, 0, 0, 1]])
    T1 = T0.copy()
    T1[0, 3] = -0.6
    cams = [{"name": n, "K": K, "T": T, "width": 10, "height": 10} for n, T in (("a", T0), ("b", T1))]
    depth = np.full((10, 10), 2.0)
    pts = np.array([[0.5, 0.1, 0.0], [-0.5, 0.1, 0.0], [0.5, 0.1, -0.5]])
    assert visible_mask(pts, cams, lambda n: depth).tolist() == [True, True, False]
    assert visible_mask(pts, cams, lambda n: depth, min_views=2).tolist() == [True, False, False]
