"""Metrics against ground truth: depth maps (per pixel) and point clouds (DTU and Tanks-and-Temples style).

Depth: over pixels valid in both maps (``> 0`` and finite), the mean absolute relative error
``|p - g| / g``, the RMSE and MAE, the fraction of pixels within relative thresholds (1/2/5 %) and
absolute thresholds, and the completeness = valid-in-both / valid-in-GT. Images combine by
summing per-pixel statistics (each pixel counts once, whatever its image).

Points: ``accuracy`` = distances from each predicted point to the ground truth,
``completeness`` = distances from each ground-truth point to the prediction (means and
medians, DTU style; ``overall`` is their mean); ``precision`` / ``recall`` = fraction of those
distances below ``tau`` and ``fscore`` their harmonic mean (Tanks-and-Temples style).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from ..errors import DependencyError, InputError

REL_THRESHOLDS = (0.01, 0.02, 0.05)


# ----------------------------------------------------------------------------- depth


def _thr_key(prefix: str, t: float) -> str:
    return f"{prefix}_{t:g}"


def depth_error_sums(pred: np.ndarray, gt: np.ndarray, *, rel_thresholds: Sequence[float] = REL_THRESHOLDS,
                     abs_thresholds: Sequence[float] = ()) -> dict[str, float]:
    """Summable statistics of one depth map against its ground truth.

    pred (H,W), gt (H,W) z-depths, 0 (or non-finite) = invalid. Returns counts and sums that
    :func:`finish_depth_metrics` turns into metrics; sums of several images add up key by key.
    """
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise InputError(f"prediction is {pred.shape[-1]}x{pred.shape[0]} but ground truth is "
                         f"{gt.shape[-1]}x{gt.shape[0]}", fix="compare depth maps of the same size")
    gt_ok = np.isfinite(gt) & (gt > 0)
    both = gt_ok & np.isfinite(pred) & (pred > 0)
    p, g = pred[both], gt[both]
    err = np.abs(p - g)
    rel = err / g
    out = {"n_gt": float(gt_ok.sum()), "n": float(both.sum()), "sum_abs_rel": float(rel.sum()),
           "sum_sq": float((err ** 2).sum()), "sum_abs": float(err.sum())}
    for t in rel_thresholds:
        out[_thr_key("count_rel", t)] = float((rel < t).sum())
    for t in abs_thresholds:
        out[_thr_key("count_abs", t)] = float((err < t).sum())
    return out


def add_sums(sums: Sequence[dict[str, float]]) -> dict[str, float]:
    total: dict[str, float] = {}
    for s in sums:
        for k, v in s.items():
            total[k] = total.get(k, 0.0) + v
    return total


def finish_depth_metrics(sums: dict[str, float]) -> dict[str, float | None]:
    """Metrics from (summed) :func:`depth_error_sums`; None where no pixel is valid in both."""
    n, n_gt = sums.get("n", 0.0), sums.get("n_gt", 0.0)
    ok = n > 0
    out: dict[str, float | None] = {
        "abs_rel": sums["sum_abs_rel"] / n if ok else None,
        "rmse": float(np.sqrt(sums["sum_sq"] / n)) if ok else None,
        "mae": sums["sum_abs"] / n if ok else None,
    }
    for k, v in sums.items():
        if k.startswith("count_rel_") or k.startswith("count_abs_"):
            out["within_" + k[len("count_"):]] = v / n if ok else None
    out["completeness"] = n / n_gt if n_gt > 0 else None
    out["pixels"] = int(n)
    out["gt_pixels"] = int(n_gt)
    return out


def depth_metrics(pred: np.ndarray, gt: np.ndarray, *, rel_thresholds: Sequence[float] = REL_THRESHOLDS,
                  abs_thresholds: Sequence[float] = ()) -> dict[str, float | None]:
    """Depth metrics of one map: abs_rel, rmse, mae, within_rel_T, within_abs_T, completeness, pixels."""
    return finish_depth_metrics(depth_error_sums(pred, gt, rel_thresholds=rel_thresholds,
                                                 abs_thresholds=abs_thresholds))


# ----------------------------------------------------------------------------- points


def _kdtree():
    try:
        from scipy.spatial import cKDTree  # noqa: PLC0415
    except ImportError as e:  # pragma: no cover - scipy ships with the environment
        raise DependencyError(f"scipy is needed for nearest-neighbour distances ({e})", fix="pip install scipy") from e
    return cKDTree


def nearest_distances(query: np.ndarray, reference: np.ndarray, *, exact_within: float | None = None,
                      far_eps: float = 0.1) -> np.ndarray:
    """Distance from each query point (N,3) to its nearest reference point (M,3) -> (N,) float64.

    +inf for every query point when the reference is empty. With ``exact_within``, distances up
    to it are exact and larger ones are found with an approximate search, at most ``1 + far_eps``
    times the true distance (a k-d tree is slow for queries far from a thin surface cloud).
    """
    query = np.asarray(query, np.float64).reshape(-1, 3)
    reference = np.asarray(reference, np.float64).reshape(-1, 3)
    if len(reference) == 0:
        return np.full(len(query), np.inf)
    if len(query) == 0:
        return np.zeros(0)
    tree = _kdtree()(reference)
    if exact_within is None:
        d, _ = tree.query(query, k=1, workers=-1)
        return np.asarray(d, np.float64)
    d, _ = tree.query(query, k=1, distance_upper_bound=float(exact_within), workers=-1)
    d = np.asarray(d, np.float64)
    far = ~np.isfinite(d)
    if far.any():
        d[far], _ = tree.query(query[far], k=1, eps=far_eps, workers=-1)
    return d


def point_spacing(points: np.ndarray, *, sample: int = 20000, seed: int = 0) -> float:
    """Median distance from a point to its nearest other point (on a seeded subsample)."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) < 2:
        return 0.0
    rng = np.random.default_rng(seed)
    q = points if len(points) <= sample else points[rng.choice(len(points), sample, replace=False)]
    d, _ = _kdtree()(points).query(q, k=2, workers=-1)
    return float(np.median(d[:, 1]))


def in_bbox(points: np.ndarray, bbox: Sequence[float] | None) -> np.ndarray:
    """(N,) bool: inside ``bbox`` = (xmin, ymin, zmin, xmax, ymax, zmax) (all True when None)."""
    points = np.asarray(points).reshape(-1, 3)
    if bbox is None:
        return np.ones(len(points), bool)
    lo, hi = np.asarray(bbox[:3], float), np.asarray(bbox[3:], float)
    return np.all((points >= lo) & (points <= hi), axis=1)


def distance_metrics(acc: np.ndarray, comp: np.ndarray, tau: float, *,
                     max_dist: float | None = None) -> dict[str, float | int | None]:
    """Metrics from accuracy distances (prediction -> GT, (N,)) and completeness distances (GT -> prediction, (M,)).

    ``max_dist`` (DTU style) leaves distances above it out of the means and medians (not out of
    precision / recall). Means are None when no distance is left.
    """
    if not tau > 0:
        raise InputError(f"tau must be positive, got {tau}")
    acc = np.asarray(acc, np.float64)
    comp = np.asarray(comp, np.float64)

    def stats(d: np.ndarray) -> tuple[float | None, float | None]:
        if max_dist is not None:
            d = d[d <= max_dist]
        d = d[np.isfinite(d)]
        return (float(d.mean()), float(np.median(d))) if d.size else (None, None)

    acc_mean, acc_med = stats(acc)
    comp_mean, comp_med = stats(comp)
    precision = float((acc < tau).mean()) if acc.size else 0.0
    recall = float((comp < tau).mean()) if comp.size else 0.0
    fscore = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    overall = (acc_mean + comp_mean) / 2 if acc_mean is not None and comp_mean is not None else None
    return {"accuracy_mean": acc_mean, "accuracy_median": acc_med, "completeness_mean": comp_mean,
            "completeness_median": comp_med, "overall": overall, "precision": precision, "recall": recall,
            "fscore": fscore, "tau": float(tau), "points": int(acc.size), "gt_points": int(comp.size)}


def point_metrics(pred: np.ndarray, gt: np.ndarray, tau: float, *, bbox: Sequence[float] | None = None,
                  max_dist: float | None = None) -> dict[str, float | int | None]:
    """Accuracy / completeness / precision / recall / F-score of a cloud pred (N,3) against GT points (M,3).

    Both are cropped to ``bbox`` first. Distances above ``2 tau`` (and ``2 max_dist``) are
    approximate within 10 %. See :func:`distance_metrics` for the keys.
    """
    pred = np.asarray(pred, np.float64).reshape(-1, 3)
    gt = np.asarray(gt, np.float64).reshape(-1, 3)
    pred, gt = pred[in_bbox(pred, bbox)], gt[in_bbox(gt, bbox)]
    if len(gt) == 0:
        raise InputError("the ground truth has no point (inside the bounding box)",
                         fix="check the ground-truth file and --bbox")
    near = 2 * max(tau, max_dist or 0.0)  # exact where it decides precision / recall
    return distance_metrics(nearest_distances(pred, gt, exact_within=near), nearest_distances(gt, pred, exact_within=near),
                            tau, max_dist=max_dist)
