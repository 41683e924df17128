"""Pinhole intrinsics that follow resize, crop and flip exactly.

Pixel centres sit at integer coordinates (OpenCV convention), so resizing by ``s`` maps a
coordinate ``u`` to ``(u + 0.5) * s - 0.5``. All functions take ``(..., 3, 3)`` tensors and return
new tensors.
"""

from __future__ import annotations

from torch import Tensor

__all__ = ["crop_intrinsics", "flip_intrinsics", "resize_intrinsics", "scale_intrinsics"]


def scale_intrinsics(K: Tensor, sx: float | Tensor, sy: float | Tensor) -> Tensor:
    """Intrinsics after scaling the image by ``sx`` horizontally and ``sy`` vertically."""
    out = K.clone()
    out[..., 0, 0] = K[..., 0, 0] * sx
    out[..., 0, 1] = K[..., 0, 1] * sx
    out[..., 1, 1] = K[..., 1, 1] * sy
    out[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    out[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return out


def resize_intrinsics(K: Tensor, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> Tensor:
    """Intrinsics after resizing an image of size ``from_hw`` = (H, W) to ``to_hw``."""
    return scale_intrinsics(K, to_hw[1] / from_hw[1], to_hw[0] / from_hw[0])


def crop_intrinsics(K: Tensor, top: float, left: float) -> Tensor:
    """Intrinsics after cropping (or, with negative offsets, padding) at ``(top, left)``."""
    out = K.clone()
    out[..., 0, 2] = K[..., 0, 2] - left
    out[..., 1, 2] = K[..., 1, 2] - top
    return out


def flip_intrinsics(K: Tensor, width: int) -> Tensor:
    """Intrinsics after a horizontal flip of an image ``width`` pixels wide (skew changes sign)."""
    out = K.clone()
    out[..., 0, 2] = (width - 1) - K[..., 0, 2]
    out[..., 0, 1] = -K[..., 0, 1]
    return out
