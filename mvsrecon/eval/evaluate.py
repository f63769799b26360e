"""Evaluations on files: depth maps (files or folders matched by name) and point clouds against a
ground-truth cloud, mesh or synthetic scene.

Ground truth for ``evaluate_points``:

* a PLY point cloud: distances to its points;
* a PLY mesh (has faces): accuracy is the exact distance to the surface, completeness uses
  points sampled uniformly on the surface (seeded), at least as dense as the cloud (as many
  samples as the cloud has points, and one per ``spacing^2`` of area where ``spacing`` is the
  cloud's median nearest-neighbour distance);
* a synthetic scene's ``gt/`` folder (or the scene folder holding it): ``gt/mesh.ply`` as
  above, completeness measured on the part of the surface that some camera sees (by the GT
  depth maps), and ``tau`` defaults to 1 % of ``gt/scene.json``'s ``extent``.

Distances above ``2 tau`` are found with an approximate nearest-neighbour search (within 10 %):
they change means a little, never precision or recall.

Without a given ``tau`` or a synthetic extent, ``tau`` is 1 % of the ground truth's bounding-box
diagonal (reported in the result).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import DependencyError, FormatError, InputError
from .ground_truth import mesh_distances, sample_mesh, triangle_areas, visible_mask
from .metrics import (REL_THRESHOLDS, add_sums, depth_error_sums, distance_metrics, finish_depth_metrics,
                      in_bbox, nearest_distances, point_spacing)

DEPTH_SUFFIXES = (".pfm", ".bin", ".npy")


# ----------------------------------------------------------------------------- depth maps


def load_depth(path: str | Path) -> np.ndarray:
    """A depth map from ``.pfm``, COLMAP ``.bin`` or ``.npy`` -> (H,W) float32."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".pfm":
        from ..io.pfm import read_pfm

        a = read_pfm(path)
    elif suffix == ".bin":
        from ..io.colmap_dense import read_colmap_array

        a = read_colmap_array(path)
    elif suffix == ".npy":
        try:
            a = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise FormatError(f"cannot read .npy depth map: {e}", path) from e
    else:
        raise InputError(f"unknown depth map format '{path.suffix}'", path, "use .pfm, COLMAP .bin or .npy")
    a = np.asarray(a, np.float32)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim != 2:
        raise FormatError(f"a depth map must have one channel, this one has shape {a.shape}", path)
    return a


def depth_key(path: Path) -> str:
    """The image name a depth file belongs to: ``0003.png.pfm`` / ``0003.png.geometric.bin`` -> ``0003.png``."""
    name = path.name
    for suffix in (".geometric.bin", ".photometric.bin", ".bin", ".pfm", ".npy"):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return name


def _depth_files(folder: Path) -> dict[str, Path]:
    """{image name: depth file} of a folder (or of its depth/, gt/depth/ or stereo/depth_maps/)."""
    for sub in (folder, folder / "depth", folder / "gt" / "depth", folder / "stereo" / "depth_maps"):
        if not sub.is_dir():
            continue
        files = sorted(p for p in sub.iterdir() if p.is_file() and p.suffix.lower() in DEPTH_SUFFIXES
                       and not p.name.startswith("."))
        if files:
            out: dict[str, Path] = {}
            for p in files:  # prefer COLMAP's geometric maps over photometric ones
                key = depth_key(p)
                if key not in out or p.name.endswith(".geometric.bin"):
                    out[key] = p
            return out
    raise InputError("no depth maps (.pfm, .bin, .npy) in this folder", folder,
                     "pass a depth map file or a folder of them")


def match_depth_files(pred: str | Path, gt: str | Path) -> tuple[list[tuple[str, Path, Path]], list[str], list[str]]:
    """Pairs (name, prediction, ground truth) of two depth files or folders, plus the unmatched names."""
    pred, gt = Path(pred), Path(gt)
    for p in (pred, gt):
        if not p.exists():
            raise InputError("path does not exist", p)
    if pred.is_file() and gt.is_file():
        return [(depth_key(pred), pred, gt)], [], []
    if pred.is_file() != gt.is_file():
        raise InputError("compare a file with a file or a folder with a folder", pred if pred.is_file() else gt)
    P, G = _depth_files(pred), _depth_files(gt)
    common = sorted(set(P) & set(G))
    if not common:  # try names without image extensions (MVSNet-style 00000003.pfm vs 00000003.png.pfm)
        P = {Path(k).stem: v for k, v in P.items()}
        G = {Path(k).stem: v for k, v in G.items()}
        common = sorted(set(P) & set(G))
    if not common:
        raise InputError(f"no depth map names in common between the prediction ({len(P)} files) and the "
                         f"ground truth ({len(G)} files)", pred, "the files must be named after the same images")
    return [(k, P[k], G[k]) for k in common], sorted(set(P) - set(G)), sorted(set(G) - set(P))


def evaluate_depth(pred: str | Path, gt: str | Path, *, rel_thresholds: Sequence[float] = REL_THRESHOLDS,
                   abs_thresholds: Sequence[float] = ()) -> dict[str, Any]:
    """Depth metrics of a depth file (or a folder of them) against ground truth.

    Returns {"overall": metrics over all pixels, "per_image": [{"name", metrics...}],
    "unmatched_pred": [...], "unmatched_gt": [...]}.
    """
    pairs, extra_pred, extra_gt = match_depth_files(pred, gt)
    per_image, sums = [], []
    for name, p, g in pairs:
        try:
            s = depth_error_sums(load_depth(p), load_depth(g), rel_thresholds=rel_thresholds,
                                 abs_thresholds=abs_thresholds)
        except InputError as e:
            raise InputError(e.message, p, "compare depth maps of the same size") from e
        sums.append(s)
        per_image.append({"name": name, **finish_depth_metrics(s)})
    return {"overall": finish_depth_metrics(add_sums(sums)), "per_image": per_image, "images": len(pairs),
            "unmatched_pred": extra_pred, "unmatched_gt": extra_gt,
            "rel_thresholds": list(rel_thresholds), "abs_thresholds": list(abs_thresholds)}


# ----------------------------------------------------------------------------- point clouds


@dataclass
class GroundTruth:
    """A ground-truth surface: points, or a mesh (vertices + faces)."""

    points: np.ndarray
    """(M,3) GT points (the mesh's vertices for a mesh)."""
    faces: np.ndarray | None
    """(F,3) triangles, or None for a point cloud."""
    extent: float
    """The scene size used for the default tau (synthetic extent, else the bounding-box diagonal)."""
    path: Path
    kind: str
    """'mesh', 'points' or 'synthetic'."""
    cameras: list[dict] | None = None
    """Synthetic scenes: the cameras (name, K, T, width, height) whose GT depth maps tell which
    part of the surface is seen; completeness is measured on that part only."""
    depth_dir: Path | None = None
    """Synthetic scenes: the folder of the GT depth maps (``<name>.pfm``)."""


def load_ground_truth(path: str | Path) -> GroundTruth:
    """A PLY cloud or mesh, or a synthetic scene's gt/ folder (or the folder holding gt/)."""
    from ..io.ply import read_ply

    path = Path(path)
    if not path.exists():
        raise InputError("ground truth not found", path)
    extent = None
    kind = None
    cameras, depth_dir = None, None
    if path.is_dir():
        gt_dir = path if (path / "mesh.ply").is_file() else path / "gt"
        if not (gt_dir / "mesh.ply").is_file():
            raise InputError("this folder holds no ground-truth mesh (gt/mesh.ply)", path,
                             "pass a PLY cloud or mesh, or a synthetic scene's gt/ folder")
        scene_json = gt_dir / "scene.json"
        if scene_json.is_file():
            try:
                doc = json.loads(scene_json.read_text())
                extent = float(doc.get("extent"))
            except (ValueError, TypeError) as e:
                raise FormatError("gt/scene.json has no numeric 'extent'", scene_json) from e
            if doc.get("cameras"):
                cameras = doc["cameras"]
                depth_dir = gt_dir / "depth" if (gt_dir / "depth").is_dir() else None
        path = gt_dir / "mesh.ply"
        kind = "synthetic"
    data = read_ply(path)
    pts = np.asarray(data["xyz"], np.float64)
    faces = data.get("faces")
    faces = None if faces is None or len(faces) == 0 else np.asarray(faces, np.int64)
    if len(pts) == 0:
        raise InputError("the ground truth has no vertices", path)
    if extent is None:
        extent = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    return GroundTruth(points=pts, faces=faces, extent=extent, path=path,
                       kind=kind or ("mesh" if faces is not None else "points"), cameras=cameras, depth_dir=depth_dir)


def point_distances(cloud: str | Path | np.ndarray, gt: str | Path | GroundTruth, *,
                    bbox: Sequence[float] | None = None, seed: int = 0, max_samples: int = 5_000_000,
                    exact_within: float | None = None,
                    min_views: int = 1) -> tuple[np.ndarray, np.ndarray, GroundTruth, dict[str, Any]]:
    """Accuracy distances (cloud -> GT, (N,)) and completeness distances (GT -> cloud, (M,)), the
    ground truth, and facts about how they were measured (see :func:`evaluate_points`). Distances
    above ``exact_within`` (None: all exact) are approximate within 10 %. With GT cameras, the
    completeness is over the GT surface that at least ``min_views`` of them see."""
    if isinstance(cloud, (str, Path)):
        from ..io.ply import read_ply

        pred = np.asarray(read_ply(cloud)["xyz"], np.float64)
    else:
        pred = np.asarray(cloud, np.float64).reshape(-1, 3)
    truth = gt if isinstance(gt, GroundTruth) else load_ground_truth(gt)
    if bbox is not None and len(bbox) != 6:
        raise InputError(f"--bbox needs 6 numbers (xmin,ymin,zmin,xmax,ymax,zmax), got {len(bbox)}")
    pred = pred[in_bbox(pred, bbox)]
    info: dict[str, Any] = {"gt": str(truth.path), "gt_kind": truth.kind,
                            "bbox": list(bbox) if bbox is not None else None, "seed": seed}
    if truth.faces is None:
        gt_pts = truth.points[in_bbox(truth.points, bbox)]
        if len(gt_pts) == 0:
            raise InputError("the ground truth has no point inside the bounding box", truth.path, "check --bbox")
        acc = nearest_distances(pred, gt_pts, exact_within=exact_within)
        info["accuracy_to"] = "GT points"
    else:
        area = float(triangle_areas(truth.points, truth.faces).sum())
        spacing = point_spacing(pred, seed=seed) if len(pred) > 1 else 0.0
        n = max(len(pred), math.ceil(area / spacing ** 2) if spacing > 0 else 0, 10000)
        info["gt_samples_wanted"] = int(n)
        n = min(n, max_samples)
        gt_pts = sample_mesh(truth.points, truth.faces, n, seed=seed)
        gt_pts = gt_pts[in_bbox(gt_pts, bbox)]
        if truth.cameras:
            tol = 0.002
            gt_pts = gt_pts[visible_mask(gt_pts, truth.cameras, _gt_depth_reader(truth), rel_tol=tol,
                                         min_views=min_views)]
            seen_by = "a camera" if min_views == 1 else f"at least {min_views} cameras"
            info["gt_surface"] = (f"seen by {seen_by} (GT depth within {tol:.1%}"
                                  + (")" if truth.depth_dir else ", depth ray-cast from the GT mesh)"))
        if len(gt_pts) == 0:
            raise InputError("the ground-truth mesh has no (seen) surface inside the bounding box", truth.path,
                             "check --bbox")
        try:
            acc = mesh_distances(pred, truth.points, truth.faces)
            info["accuracy_to"] = "GT mesh surface (exact)"
        except DependencyError:  # no usable open3d: fall back to the samples
            acc = nearest_distances(pred, gt_pts, exact_within=exact_within)
            info["accuracy_to"] = "GT surface samples"
        info["gt_area"] = area
    comp = nearest_distances(gt_pts, pred, exact_within=exact_within)
    return acc, comp, truth, info


def _gt_depth_reader(truth: GroundTruth):
    """name -> (H,W) GT depth: the stored gt/depth maps, else ray-cast from the GT mesh."""
    if truth.depth_dir is not None:
        from ..io.pfm import read_pfm

        return lambda name: read_pfm(truth.depth_dir / f"{name}.pfm")
    from .ground_truth import depth_from_mesh

    cams = {c["name"]: c for c in truth.cameras or []}

    def cast(name: str):
        c = cams[name]
        return depth_from_mesh(truth.points, truth.faces, np.asarray(c["K"]), np.asarray(c["T"]),
                               int(c["width"]), int(c["height"]))

    return cast


def default_tau(truth: GroundTruth) -> tuple[float, str]:
    """1 % of the synthetic extent, else 1 % of the GT bounding-box diagonal, and which it was."""
    return 0.01 * truth.extent, ("1% of the synthetic extent" if truth.kind == "synthetic"
                                 else "1% of the GT bbox diagonal")


def evaluate_points(cloud: str | Path | np.ndarray, gt: str | Path | GroundTruth, *, tau: float | None = None,
                    bbox: Sequence[float] | None = None, max_dist: float | None = None, seed: int = 0,
                    max_samples: int = 5_000_000, align: str | Path | None = None,
                    min_views: int = 1) -> dict[str, Any]:
    """Accuracy, completeness, precision, recall and F-score of a cloud against a ground truth.

    ``cloud`` is a PLY path or (N,3) points; ``gt`` a path (see the module doc) or a loaded
    :class:`GroundTruth`; ``bbox`` = (xmin, ymin, zmin, xmax, ymax, zmax) crops both;
    ``max_dist`` leaves larger distances out of the means (DTU); ``align`` (an ``mvsrecon run``
    output or COLMAP model) first moves the cloud from that SfM frame into the GT frame by the
    similarity between its cameras and the GT cameras; ``min_views`` limits the completeness to
    the GT surface seen by at least that many GT cameras (multi-view stereo needs two or more
    views of a surface; 1 = all the surface any camera sees). Returns the metrics with the settings
    used (tau and how it was chosen, GT kind, GT sample count, seed, alignment).
    """
    if min_views < 1:
        raise InputError(f"--min-views must be at least 1, got {min_views}")
    truth = gt if isinstance(gt, GroundTruth) else load_ground_truth(gt)
    if truth.cameras and min_views > len(truth.cameras):
        raise InputError(f"--min-views {min_views}: the ground truth has {len(truth.cameras)} cameras, so no "
                         "surface is seen by that many", truth.path,
                         f"use --min-views {len(truth.cameras)} or less (2: what MVS can triangulate)")
    align_info: dict[str, Any] = {}
    if align is not None:
        from ..io.ply import read_ply
        from .align import align_points

        pts = np.asarray(read_ply(cloud)["xyz"], np.float64) if isinstance(cloud, (str, Path)) else cloud
        cloud, align_info = align_points(pts, align, truth.cameras)
    tau_source = "given"
    if tau is None:
        tau, tau_source = default_tau(truth)
    near = 2 * max(tau, max_dist or 0.0)  # exact where it decides precision / recall
    acc, comp, truth, info = point_distances(cloud, truth, bbox=bbox, seed=seed, max_samples=max_samples,
                                             exact_within=near, min_views=min_views)
    out = distance_metrics(acc, comp, tau, max_dist=max_dist)
    out.update(info)
    out.update(align_info)
    out["tau_source"] = tau_source
    return out
