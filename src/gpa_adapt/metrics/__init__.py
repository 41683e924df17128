"""Trajectory and depth metrics: alignment, ATE / RPE / KITTI errors, depth errors, torchmetrics classes.

Layers as in torchmetrics: ``errors`` (raw per-frame errors) -> ``functional`` (aligned pair ->
metrics) -> ``trajectory`` (``Metric`` classes, DDP-safe states); ``evaluate`` reads files and prints.
Depth: ``depth`` (functional, the Monodepth2 protocol) -> ``depth_metric`` (:class:`DepthErrors`);
``depth_files`` scores folders of predicted depth maps. ``window`` scores the poses inside one window.
"""

from gpa_adapt.metrics.align import ALIGN_MODES, Similarity, align_trajectory, umeyama
from gpa_adapt.metrics.depth import (
    DEPTH_CROPS,
    DEPTH_METRICS,
    DEPTH_SCALINGS,
    depth_crop_mask,
    depth_errors,
    depth_valid_mask,
)
from gpa_adapt.metrics.depth_files import evaluate_depth_files, format_depth_table, read_predicted_depth
from gpa_adapt.metrics.depth_metric import DepthErrors
from gpa_adapt.metrics.errors import (
    KITTI_SEGMENT_LENGTHS,
    devkit_rotation_angle,
    error_statistics,
    kitti_segment_errors,
    path_length,
    position_errors,
    relative_pose_errors,
    rpe_pairs,
)
from gpa_adapt.metrics.evaluate import associate, associate_timestamps, evaluate_files, format_results_table
from gpa_adapt.metrics.functional import evaluate_trajectories, prepare_pair
from gpa_adapt.metrics.trajectory import AbsoluteTrajectoryError, KittiOdometryError, RelativePoseError
from gpa_adapt.metrics.window import window_pose_errors

__all__ = [
    "ALIGN_MODES",
    "DEPTH_CROPS",
    "DEPTH_METRICS",
    "DEPTH_SCALINGS",
    "KITTI_SEGMENT_LENGTHS",
    "AbsoluteTrajectoryError",
    "DepthErrors",
    "KittiOdometryError",
    "RelativePoseError",
    "Similarity",
    "align_trajectory",
    "associate",
    "associate_timestamps",
    "depth_crop_mask",
    "depth_errors",
    "depth_valid_mask",
    "devkit_rotation_angle",
    "error_statistics",
    "evaluate_depth_files",
    "evaluate_files",
    "evaluate_trajectories",
    "format_depth_table",
    "format_results_table",
    "kitti_segment_errors",
    "path_length",
    "position_errors",
    "prepare_pair",
    "read_predicted_depth",
    "relative_pose_errors",
    "rpe_pairs",
    "umeyama",
    "window_pose_errors",
]
