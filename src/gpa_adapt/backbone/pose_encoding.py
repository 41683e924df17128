"""Conversions between VGGT's 9-number pose encoding ``absT_quaR_FoV`` and camera matrices.

Encoding ``(..., 9)``: world-to-camera translation (3), world-to-camera rotation quaternion in
``xyzw`` order (4, need not be unit), vertical and horizontal field of view in radians (2).
Intrinsics have the principal point at ``(W/2, H/2)`` of the network input image. The quaternion
formulas (scalar-last, ``s = 2/|q|²``) are those of :mod:`gpa_adapt.geometry.se3`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from gpa_adapt.errors import ConfigError
from gpa_adapt.geometry.se3 import matrix_to_quaternion, quaternion_to_matrix

__all__ = ["extri_intri_to_pose_encoding", "pose_encoding_to_extri_intri"]

_SUPPORTED = ("absT_quaR_FoV",)


def _check_type(pose_encoding_type: str) -> None:
    if pose_encoding_type not in _SUPPORTED:
        raise ConfigError(
            f"pose encoding type {pose_encoding_type!r} is not supported; expected one of {_SUPPORTED}"
        )


def pose_encoding_to_extri_intri(
    pose_encoding: Tensor, image_size_hw: tuple[int, int], pose_encoding_type: str = "absT_quaR_FoV"
) -> tuple[Tensor, Tensor]:
    """``(..., 9)`` encoding -> world-to-camera extrinsics ``(..., 3, 4)`` and intrinsics ``(..., 3, 3)``.

    ``fy = (H/2)/tan(fov_h/2)``, ``fx = (W/2)/tan(fov_w/2)``, principal point ``(W/2, H/2)``.
    """
    _check_type(pose_encoding_type)
    height, width = image_size_hw
    translation, quat, fov_h, fov_w = (
        pose_encoding[..., :3],
        pose_encoding[..., 3:7],
        pose_encoding[..., 7],
        pose_encoding[..., 8],
    )
    extrinsics = torch.cat([quaternion_to_matrix(quat, order="xyzw"), translation[..., None]], dim=-1)
    fy = (height / 2.0) / torch.tan(fov_h / 2.0)
    fx = (width / 2.0) / torch.tan(fov_w / 2.0)
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    intrinsics = torch.stack(
        [fx, zero, zero + width / 2.0, zero, fy, zero + height / 2.0, zero, zero, one], dim=-1
    ).reshape(*fx.shape, 3, 3)
    return extrinsics, intrinsics


def extri_intri_to_pose_encoding(
    extrinsics_w2c: Tensor,
    intrinsics: Tensor,
    image_size_hw: tuple[int, int],
    pose_encoding_type: str = "absT_quaR_FoV",
) -> Tensor:
    """World-to-camera extrinsics ``(..., 3, 4)`` (or 4x4) and intrinsics ``(..., 3, 3)`` -> ``(..., 9)``."""
    _check_type(pose_encoding_type)
    height, width = image_size_hw
    quat = matrix_to_quaternion(extrinsics_w2c[..., :3, :3], order="xyzw")
    translation = extrinsics_w2c[..., :3, 3]
    fov_h = 2.0 * torch.atan((height / 2.0) / intrinsics[..., 1, 1])
    fov_w = 2.0 * torch.atan((width / 2.0) / intrinsics[..., 0, 0])
    return torch.cat([translation, quat, fov_h[..., None], fov_w[..., None]], dim=-1)
