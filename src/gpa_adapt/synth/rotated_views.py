"""Exact views of rendered frames from cameras turned about their own centres.

A camera that only rotates sees the same rays, so its image is a homography of the original:
a pixel ``p'`` of the turned camera looks along ``d = R K'^-1 p'`` in the original camera, which
lands on ``K d / d_z``. Depth follows exactly (``z' = z / d_z`` for ``K'^-1 p'`` with unit z), and
the camera-to-world pose becomes ``P @ [[R, 0], [0, 1]]``. Frames rendered with a margin around the
crop keep every sampled ray inside the image for small turns (nothing is filled in), which is what
makes this usable as supervised pre-training data: camera shake that the street's appearance cannot
predict, so a network has to measure rotation between frames instead of guessing it from the road.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from gpa_adapt.errors import ConfigError
from gpa_adapt.geometry.camera import pixel_grid, pixels_to_grid

__all__ = ["rotated_views"]


def rotated_views(
    images: Tensor, depth: Tensor, poses: Tensor, K: Tensor, rotations: Tensor, size: tuple[int, int]
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Centred ``size`` = (H, W) crops of frames seen by cameras turned by ``rotations``.

    Args:
        images: ``(S, 3, Hb, Wb)`` frames rendered with a margin (``Hb >= H``, ``Wb >= W``).
        depth: ``(S, Hb, Wb)`` metric z-depth, 0 = no surface (stays 0).
        poses: ``(S, 4, 4)`` camera-to-world poses of the frames.
        K: ``(3, 3)`` intrinsics of the ``Hb x Wb`` frames.
        rotations: ``(S, 3, 3)`` each turned camera's axes in the original camera's coordinates
            (identity = the plain centre crop).
        size: ``(H, W)`` of the output.

    Returns:
        ``images (S, 3, H, W)`` (bilinear), ``depth (S, H, W)`` (nearest source pixel, converted to
        the turned camera's z), ``poses (S, 4, 4)`` float64 and the crop's ``K (3, 3)`` float64.
        Rays that leave the margin read the nearest border pixel.
    """
    frames, _, height_big, width_big = images.shape
    height, width = size
    if height > height_big or width > width_big:
        raise ConfigError(f"rotated_views: crop {size} is larger than the frames ({height_big}, {width_big})")
    if rotations.shape != (frames, 3, 3) or poses.shape != (frames, 4, 4) or depth.shape[0] != frames:
        raise ConfigError(
            f"rotated_views: expected rotations ({frames}, 3, 3), poses ({frames}, 4, 4) and depth "
            f"({frames}, H, W), got {tuple(rotations.shape)}, {tuple(poses.shape)}, {tuple(depth.shape)}"
        )
    K_big = K.double()
    K_crop = K_big.clone()
    K_crop[0, 2] -= (width_big - width) / 2
    K_crop[1, 2] -= (height_big - height) / 2
    uv = pixel_grid(height, width, dtype=torch.float64).reshape(-1, 2)
    rays = torch.cat([uv, torch.ones_like(uv[:, :1])], -1) @ torch.linalg.inv(K_crop).T
    seen = torch.einsum("sij,nj->sni", rotations.double(), rays)
    pixels = torch.einsum("ij,snj->sni", K_big, seen)
    pixels = pixels[..., :2] / pixels[..., 2:3]
    grid = pixels_to_grid(pixels, height_big, width_big).reshape(frames, height, width, 2).to(images.dtype)
    out_images = F.grid_sample(images, grid, mode="bilinear", padding_mode="border", align_corners=False)
    source_depth = F.grid_sample(
        depth[:, None].to(images.dtype), grid, mode="nearest", padding_mode="border", align_corners=False
    )[:, 0]
    out_depth = source_depth / seen[..., 2].reshape(frames, height, width).to(images.dtype)
    out_poses = poses.double().clone()
    out_poses[:, :3, :3] = out_poses[:, :3, :3] @ rotations.double()
    return out_images, out_depth, out_poses, K_crop
