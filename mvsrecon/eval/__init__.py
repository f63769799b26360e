"""Metrics against ground truth: depth maps and point clouds."""
from .evaluate import (GroundTruth, default_tau, evaluate_depth, evaluate_points, load_depth, load_ground_truth,
                       match_depth_files, point_distances)
from .ground_truth import mesh_distances, sample_mesh, triangle_areas
from .metrics import (depth_error_sums, depth_metrics, distance_metrics, finish_depth_metrics, nearest_distances,
                      point_metrics, point_spacing)

__all__ = ["GroundTruth", "default_tau", "depth_error_sums", "depth_metrics", "distance_metrics", "evaluate_depth",
           "evaluate_points", "finish_depth_metrics", "load_depth", "load_ground_truth", "match_depth_files",
           "mesh_distances", "nearest_distances", "point_distances", "point_metrics", "point_spacing", "sample_mesh", "triangle_areas"]
