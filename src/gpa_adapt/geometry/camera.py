"""Pinhole back-projection, projection and pixel <-> ``grid_sample`` coordinates.

Convention:
    Pixel ``(u, v)`` is column ``u``, row ``v``; its centre sits at the integer coordinate
    ``(u, v)`` (OpenCV). ``grid_sample`` is always called with ``align_corners=False`` and the
    normalised coordinate ``x = (2u + 1) / W - 1``, ``y = (2v + 1) / H - 1``, so sampling at the
    pixel centres reproduces an image exactly. Depth is metric z-depth along the optical axis.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["backproject", "grid_to_pixels", "pixel_grid", "pixels_to_grid", "project"]


def pixel_grid(
    height: int, width: int, *, device: torch.device | str | None = None, dtype: torch.dtype | None = None
) -> Tensor:
    """Pixel-centre coordinates ``(H, W, 2)`` holding ``(u, v)`` = (column, row)."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype or torch.float32),
        torch.arange(width, device=device, dtype=dtype or torch.float32),
        indexing="ij",
    )
    return torch.stack([u, v], dim=-1)


def backproject(depth: Tensor, K: Tensor) -> Tensor:
    """Camera-frame 3-D points ``(..., H, W, 3)`` of every pixel of ``depth`` ``(..., H, W)``.

    ``K`` is ``(..., 3, 3)`` (leading dimensions broadcast against those of ``depth``). The point of
    pixel ``(u, v)`` is ``depth[v, u] * K^-1 [u, v, 1]^T``, so its z-coordinate equals the depth.
    """
    height, width = depth.shape[-2:]
    pix = pixel_grid(height, width, device=depth.device, dtype=depth.dtype)
    pix_h = torch.cat([pix, torch.ones_like(pix[..., :1])], dim=-1)
    rays = torch.einsum("...ij,hwj->...hwi", torch.linalg.inv(K), pix_h)
    return depth[..., None] * rays


def project(points: Tensor, K: Tensor, eps: float = 1e-6) -> tuple[Tensor, Tensor]:
    """Pixel coordinates ``(..., 2)`` and depths ``(...)`` of camera-frame points ``(..., 3)``.

    ``K`` must broadcast to ``points.shape[:-1] + (3, 3)``. Points with ``z <= eps`` get finite but
    meaningless coordinates; callers mask them with the returned depth.
    """
    proj = (K @ points[..., None])[..., 0]
    z = proj[..., 2]
    uv = proj[..., :2] / torch.where(z > eps, z, torch.full_like(z, eps))[..., None]
    return uv, points[..., 2]


def pixels_to_grid(uv: Tensor, height: int, width: int) -> Tensor:
    """``grid_sample`` coordinates (``align_corners=False``) of pixel coordinates ``(..., 2)``."""
    scale = uv.new_tensor([2.0 / width, 2.0 / height])
    offset = uv.new_tensor([1.0 / width - 1.0, 1.0 / height - 1.0])
    return uv * scale + offset


def grid_to_pixels(grid: Tensor, height: int, width: int) -> Tensor:
    """Inverse of :func:`pixels_to_grid`: pixel coordinates ``(..., 2)`` of normalised ones."""
    size = grid.new_tensor([width, height])
    return ((grid + 1.0) * size - 1.0) / 2.0
