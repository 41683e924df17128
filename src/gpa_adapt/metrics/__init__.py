"""Trajectory metrics: Umeyama alignment, ATE / RPE / KITTI errors, torchmetrics wrappers, file evaluation."""

from gpa_adapt.metrics.align import ALIGN_MODES, Similarity, align_trajectory, reanchor, umeyama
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
from gpa_adapt.metrics.evaluate import (
    associate,
    associate_timestamps,
    evaluate_files,
    evaluate_trajectories,
    format_results_table,
)
from gpa_adapt.metrics.torchmetrics_ import AbsoluteTrajectoryError, KittiOdometryError, RelativePoseError

__all__ = [
    "ALIGN_MODES",
    "KITTI_SEGMENT_LENGTHS",
    "AbsoluteTrajectoryError",
    "KittiOdometryError",
    "RelativePoseError",
    "Similarity",
    "align_trajectory",
    "associate",
    "associate_timestamps",
    "devkit_rotation_angle",
    "error_statistics",
    "evaluate_files",
    "evaluate_trajectories",
    "format_results_table",
    "kitti_segment_errors",
    "path_length",
    "position_errors",
    "reanchor",
    "relative_pose_errors",
    "rpe_pairs",
    "umeyama",
]
