"""Differentiable inverse warping of source frames into target frames, all pairs at once.

For a pair (target t, source s) every target pixel ``p`` with depth ``D_t(p)`` is lifted to 3-D,
moved into the source camera with ``T_t→s = inv(P_s) @ P_t`` and projected with ``K_s``. The source
image and the source depth are sampled there with bilinear ``grid_sample`` (one call for the images,
one for the depths, each covering all pairs of all windows), which gives

* ``warped``: the synthesised target view ``I_{s→t}``;
* ``sampled_depth``: ``D_s'``, the source depth map interpolated at the projection (SC-Depth's
  "projected depth");
* ``computed_depth``: ``D_t^s``, the z-coordinate of the target point in the source camera (the
  depth the target geometry predicts for the source view, SC-Depth's "computed depth");
* ``valid``: the projection lands inside the source image (between the outermost pixel centres, so
  bilinear sampling never reads padding), the point lies in front of both cameras
  (``D_t > min_depth`` and ``D_t^s > min_depth``) and the sampled source depth is positive
  (``D_s' > min_depth``, which excludes sky / missing depth stored as 0).

Convention:
    Pixel centres at integer coordinates, ``grid_sample(..., align_corners=False)`` with
    ``x = (2u + 1) / W - 1`` (see :mod:`gpa_adapt.geometry.camera`), so the identity warp reproduces
    the source image. kornia's warping helpers return no validity mask and normalise with the
    ``align_corners=True`` convention, which is why this module does the projection itself.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from gpa_adapt.geometry.camera import pixel_grid, pixels_to_grid
from gpa_adapt.geometry.se3 import relative_pose

__all__ = ["ConcatenatedWarp", "WarpResult", "inverse_warp", "inverse_warp_pairs", "inverse_warp_window"]


@dataclass(frozen=True)
class WarpResult:
    """Outputs of an inverse warp over ``N`` (target, source) pairs, leading dims ``(...)``.

    Attributes:
        warped: ``(..., C, H, W)`` source image sampled at the projected target pixels.
        valid: ``(..., H, W)`` bool, see the module docstring.
        computed_depth: ``(..., H, W)`` ``D_t^s``, target points' depth in the source camera.
        sampled_depth: ``(..., H, W)`` ``D_s'``, source depth sampled at the projection.
        grid: ``(..., H, W, 2)`` the normalised sampling grid that was used.
    """

    warped: Tensor
    valid: Tensor
    computed_depth: Tensor
    sampled_depth: Tensor
    grid: Tensor


class ConcatenatedWarp(WarpResult):
    """Warps of consecutive pair chunks ``(B, P_i, ...)`` seen as one :class:`WarpResult` ``(B, P)``.

    Each field is concatenated along the pair dimension on first access only, so a loss that
    computed its per-pair maps chunk by chunk does not copy the large ``warped`` / ``grid`` tensors
    unless some later term reads them.
    """

    def __init__(self, warps: Sequence[WarpResult]) -> None:
        object.__setattr__(self, "_parts", tuple(warps))
        object.__setattr__(self, "_joined", {})

    def _join(self, name: str) -> Tensor:
        joined = self.__dict__["_joined"]
        if name not in joined:
            joined[name] = torch.cat([getattr(w, name) for w in self.__dict__["_parts"]], dim=1)
        return joined[name]

    warped = property(lambda self: self._join("warped"))  # type: ignore[assignment]
    valid = property(lambda self: self._join("valid"))  # type: ignore[assignment]
    computed_depth = property(lambda self: self._join("computed_depth"))  # type: ignore[assignment]
    sampled_depth = property(lambda self: self._join("sampled_depth"))  # type: ignore[assignment]
    grid = property(lambda self: self._join("grid"))  # type: ignore[assignment]


def inverse_warp(
    source_image: Tensor,
    source_depth: Tensor,
    target_depth: Tensor,
    target_to_source: Tensor,
    K_target: Tensor,
    K_source: Tensor | None = None,
    *,
    min_depth: float = 1e-3,
) -> WarpResult:
    """Warp ``N`` source frames into their targets, all pairs in one batched ``grid_sample``.

    Args:
        source_image: ``(N, C, H, W)`` source images.
        source_depth: ``(N, H, W)`` source depth maps (sampled to give ``D_s'``).
        target_depth: ``(N, H, W)`` target depth maps ``D_t``.
        target_to_source: ``(N, 4, 4)`` ``T_t→s`` taking target-camera points to the source camera.
        K_target: ``(N, 3, 3)`` intrinsics of the target frames.
        K_source: ``(N, 3, 3)`` intrinsics of the source frames (default: ``K_target``).
        min_depth: depths at or below it count as invalid.

    Returns:
        :class:`WarpResult` with leading dimension ``N``.
    """
    n, _, height, width = source_image.shape
    K_source = K_target if K_source is None else K_source
    dtype = source_image.dtype
    pix = pixel_grid(height, width, device=source_image.device, dtype=dtype).reshape(-1, 2)
    pix_h = torch.cat([pix, torch.ones_like(pix[:, :1])], dim=-1).T  # (3, HW)
    R = target_to_source[:, :3, :3]
    t = target_to_source[:, :3, 3]
    # K_s (R D K_t^-1 p + t) = D (K_s R K_t^-1) p + K_s t: one 3x3 product per pair, not per pixel.
    M = K_source @ R @ torch.linalg.inv(K_target)
    b = (K_source @ t[..., None])[..., 0]
    depth_t = target_depth.reshape(n, 1, -1)
    cam = depth_t * (M @ pix_h) + b[..., None]  # (N, 3, HW); row 2 is the source-camera z
    z_s = cam[:, 2]
    safe_z = torch.where(z_s > min_depth, z_s, torch.full_like(z_s, min_depth))
    uv = (cam[:, :2] / safe_z[:, None]).transpose(1, 2)  # (N, HW, 2)
    grid = pixels_to_grid(uv, height, width).reshape(n, height, width, 2)
    # Points far outside (or non-finite, e.g. from a focal length gone to infinity) are invalid anyway;
    # bounding them keeps grid_sample's backward finite (it crashes on inf/NaN coordinates on CPU).
    grid = torch.nan_to_num(grid, nan=-2.0, posinf=2.0, neginf=-2.0).clamp(-2.0, 2.0)

    # Two calls rather than one on the stacked channels: the image usually needs no gradient, and
    # grid_sample's backward then skips the (scatter-heavy) input gradient for its three channels.
    sample = dict(mode="bilinear", padding_mode="border", align_corners=False)
    warped = F.grid_sample(source_image, grid, **sample)
    sampled_depth = F.grid_sample(source_depth[:, None], grid, **sample)[:, 0]

    u, v = uv[..., 0], uv[..., 1]
    inside = (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
    in_front = (depth_t[:, 0] > min_depth) & (z_s > min_depth)
    valid = (inside & in_front).reshape(n, height, width) & (sampled_depth > min_depth)
    return WarpResult(
        warped=warped,
        valid=valid,
        computed_depth=z_s.reshape(n, height, width),
        sampled_depth=sampled_depth,
        grid=grid,
    )


def inverse_warp_window(
    images: Tensor,
    depth: Tensor,
    poses: Tensor,
    intrinsics: Tensor,
    target_idx: Tensor,
    source_idx: Tensor,
    *,
    min_depth: float = 1e-3,
) -> WarpResult:
    """Warp every (target, source) pair of a batch of windows at once.

    Args:
        images: ``(B, S, C, H, W)`` frames.
        depth: ``(B, S, H, W)`` metric depth per frame.
        poses: ``(B, S, 4, 4)`` camera-to-world poses (any common world, e.g. frame 0).
        intrinsics: ``(B, 3, 3)`` shared or ``(B, S, 3, 3)`` per-frame intrinsics.
        target_idx: ``(P,)`` long, target frame of each pair.
        source_idx: ``(P,)`` long, source frame of each pair.
        min_depth: depths at or below it count as invalid.

    Returns:
        :class:`WarpResult` with leading dimensions ``(B, P)``.
    """
    T = relative_pose(poses, target_idx, source_idx)  # (B, P, 4, 4)
    return inverse_warp_pairs(images, depth, T, intrinsics, target_idx, source_idx, min_depth=min_depth)


def inverse_warp_pairs(
    images: Tensor,
    depth: Tensor,
    target_to_source: Tensor,
    intrinsics: Tensor,
    target_idx: Tensor,
    source_idx: Tensor,
    *,
    min_depth: float = 1e-3,
) -> WarpResult:
    """:func:`inverse_warp_window` with the relative poses given, ``(B, P, 4, 4)`` ``T_t→s``.

    Lets a caller compute the relative poses of all pairs once and warp them in chunks of pairs.
    """
    batch, frames, channels, height, width = images.shape
    pairs = target_idx.numel()
    if intrinsics.dim() == 3:
        intrinsics = intrinsics[:, None].expand(batch, frames, 3, 3)
    result = inverse_warp(
        images[:, source_idx].reshape(batch * pairs, channels, height, width),
        depth[:, source_idx].reshape(batch * pairs, height, width),
        depth[:, target_idx].reshape(batch * pairs, height, width),
        target_to_source.reshape(batch * pairs, 4, 4),
        intrinsics[:, target_idx].reshape(batch * pairs, 3, 3),
        intrinsics[:, source_idx].reshape(batch * pairs, 3, 3),
        min_depth=min_depth,
    )
    lead = (batch, pairs)
    return WarpResult(
        warped=result.warped.reshape(*lead, channels, height, width),
        valid=result.valid.reshape(*lead, height, width),
        computed_depth=result.computed_depth.reshape(*lead, height, width),
        sampled_depth=result.sampled_depth.reshape(*lead, height, width),
        grid=result.grid.reshape(*lead, height, width, 2),
    )
