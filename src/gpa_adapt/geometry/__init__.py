"""Geometry: SE(3) helpers, intrinsics, projection and batched inverse warping."""

from gpa_adapt.geometry.camera import backproject, grid_to_pixels, pixel_grid, pixels_to_grid, project
from gpa_adapt.geometry.intrinsics import (
    crop_intrinsics,
    flip_intrinsics,
    resize_intrinsics,
    scale_intrinsics,
)
from gpa_adapt.geometry.se3 import (
    make_se3,
    matrix_to_quaternion,
    orthonormalize_rotation,
    quaternion_to_matrix,
    relative_pose,
    rotation_angle,
    se3_inverse,
    so3_exp,
    so3_log,
)
from gpa_adapt.geometry.warp import WarpResult, inverse_warp, inverse_warp_window

__all__ = [
    "WarpResult",
    "backproject",
    "crop_intrinsics",
    "flip_intrinsics",
    "grid_to_pixels",
    "inverse_warp",
    "inverse_warp_window",
    "make_se3",
    "matrix_to_quaternion",
    "orthonormalize_rotation",
    "pixel_grid",
    "pixels_to_grid",
    "project",
    "quaternion_to_matrix",
    "relative_pose",
    "resize_intrinsics",
    "rotation_angle",
    "scale_intrinsics",
    "se3_inverse",
    "so3_exp",
    "so3_log",
]
