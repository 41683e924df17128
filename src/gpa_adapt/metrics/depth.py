"""Functional depth metrics: Eigen et al.'s error measures under the Monodepth2 evaluation protocol.

The layer under :class:`gpa_adapt.metrics.DepthErrors` (as in torchmetrics: the class accumulates
states, these functions compute). The protocol, per image:

1. valid pixels are ``min_depth < gt < max_depth`` (0 marks "no measurement" in sparse ground truth),
   optionally inside the Garg or Eigen crop;
2. ``scaling="median"`` multiplies the prediction by ``median(gt) / median(pred)`` over the valid pixels
   of that image (monocular depth has no scale); ``"sequence"`` uses one such ratio for all images
   given together, from the medians over all their valid pixels pooled; ``"none"`` keeps metric depth;
3. the scaled prediction is clamped to ``[min_depth, max_depth]``;
4. ``abs_rel = mean(|gt - pred| / gt)``, ``sq_rel = mean((gt - pred)^2 / gt)``,
   ``rmse = sqrt(mean((gt - pred)^2))``, ``rmse_log = sqrt(mean((log gt - log pred)^2))``, and
   ``a_k`` the fraction of pixels with ``max(gt / pred, pred / gt) < 1.25^k``.

A dataset's number is the mean of the per-image numbers (every image weighs the same), as Monodepth2
reports it. Medians of an even count average the two middle values (``numpy.median``). Prediction and
ground truth must already have the same size: resample the ground truth to the prediction's pixels
with :func:`gpa_adapt.data.resize_depth_nearest` (never interpolated across holes).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from gpa_adapt.errors import DataError

__all__ = [
    "DEPTH_CROPS",
    "DEPTH_METRICS",
    "DEPTH_SCALINGS",
    "depth_crop_mask",
    "depth_errors",
    "depth_scale_ratios",
    "depth_valid_mask",
    "masked_median",
]

DEPTH_METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
"""Names of the depth metrics, in the order papers print them (errors first, then accuracies)."""

DEPTH_SCALINGS = ("median", "sequence", "none")
"""Scale handling: per-image median ratio, one median ratio for all images given, or metric as is."""

DEPTH_CROPS = {
    "garg": (0.40810811, 0.99189189, 0.03594771, 0.96405229),
    "eigen": (0.3324324, 0.91351351, 0.0359477, 0.96405229),
}
"""KITTI evaluation crops as fractions ``(top, bottom, left, right)`` of the ground truth's size.

``garg`` (Garg et al. 2016) is the crop Monodepth2 applies on its ``eigen`` split; ``eigen`` is Eigen et
al.'s (2014) original crop. Row and column bounds are ``int(fraction * size)``, bottom/right exclusive.
"""


def depth_crop_mask(height: int, width: int, crop: str | None, device=None) -> Tensor:
    """Boolean ``(H, W)`` mask of a named KITTI evaluation crop (all ``True`` for ``crop=None``)."""
    mask = torch.zeros(height, width, dtype=torch.bool, device=device)
    if crop is None:
        return mask.fill_(True)
    if crop not in DEPTH_CROPS:
        raise DataError(f"depth crop must be None or one of {sorted(DEPTH_CROPS)}, got {crop!r}")
    top, bottom, left, right = DEPTH_CROPS[crop]
    mask[int(top * height) : int(bottom * height), int(left * width) : int(right * width)] = True
    return mask


def depth_valid_mask(
    gt: Tensor, *, min_depth: float = 1e-3, max_depth: float = 80.0, crop: str | None = None
) -> Tensor:
    """Valid pixels ``min_depth < gt < max_depth`` inside ``crop``: ``gt (..., H, W)`` -> bool, same shape."""
    mask = (gt > min_depth) & (gt < max_depth)
    if crop is not None:
        mask &= depth_crop_mask(gt.shape[-2], gt.shape[-1], crop, device=gt.device)
    return mask


def masked_median(values: Tensor, mask: Tensor) -> Tensor:
    """Median ``(B,)`` of ``values (B, N)`` where ``mask (B, N)``; even counts average the middle two.

    NaN for a row without a ``True``.
    """
    count = mask.sum(-1)
    ordered = torch.where(mask, values, torch.full_like(values, math.inf)).sort(-1).values
    low = ((count - 1).clamp(min=0) // 2)[:, None]
    high = (count // 2).clamp(max=values.shape[-1] - 1)[:, None]
    median = 0.5 * (ordered.gather(-1, low) + ordered.gather(-1, high))[:, 0]
    return torch.where(count > 0, median, torch.full_like(median, math.nan))


def depth_scale_ratios(pred: Tensor, gt: Tensor, mask: Tensor, scaling: str = "median") -> Tensor:
    """Factor ``(B,)`` that multiplies each prediction of ``pred, gt, mask (B, N)`` under ``scaling``."""
    if scaling == "none":
        return torch.ones(pred.shape[0], dtype=pred.dtype, device=pred.device)
    if scaling == "median":
        return masked_median(gt, mask) / masked_median(pred, mask)
    if scaling == "sequence":
        ratio = masked_median(gt.reshape(1, -1), mask.reshape(1, -1)) / masked_median(
            pred.reshape(1, -1), mask.reshape(1, -1)
        )
        return ratio.expand(pred.shape[0])
    raise DataError(f"depth scaling must be one of {DEPTH_SCALINGS}, got {scaling!r}")


def _per_image_errors(pred: Tensor, gt: Tensor, mask: Tensor) -> dict[str, Tensor]:
    count = mask.sum(-1).to(pred.dtype)
    gt = torch.where(mask, gt, torch.ones_like(gt))
    pred = torch.where(mask, pred, torch.ones_like(pred))

    def mean(x: Tensor) -> Tensor:
        return torch.where(mask, x, torch.zeros_like(x)).sum(-1) / count

    diff = gt - pred
    thresh = torch.maximum(gt / pred, pred / gt)
    return {
        "abs_rel": mean(diff.abs() / gt),
        "sq_rel": mean(diff * diff / gt),
        "rmse": mean(diff * diff).sqrt(),
        "rmse_log": mean((gt.log() - pred.log()) ** 2).sqrt(),
        "a1": mean((thresh < 1.25).to(pred.dtype)),
        "a2": mean((thresh < 1.25**2).to(pred.dtype)),
        "a3": mean((thresh < 1.25**3).to(pred.dtype)),
    }


def depth_errors(
    pred: Tensor,
    gt: Tensor,
    *,
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
    scaling: str = "median",
    crop: str | None = None,
    reduction: str = "mean",
) -> dict[str, Tensor]:
    """Depth metrics of predicted against ground-truth metric depth, ``pred, gt (H, W)`` or ``(..., H, W)``.

    Returns ``abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3`` (float64): with ``reduction="mean"`` 0-d
    tensors, the mean over the images that have at least one valid pixel (NaN if none has); with
    ``"none"`` one value per image, shape ``(...)`` (NaN for an image without valid pixels). See the
    module docstring for the protocol; ``scaling="sequence"`` treats all images given as one sequence.
    """
    if pred.shape != gt.shape or pred.ndim < 2:
        raise DataError(
            "depth_errors needs predicted and ground-truth depth of the same shape (..., H, W), got"
            f" {tuple(pred.shape)} and {tuple(gt.shape)}; resample the ground truth to the prediction's"
            " size first (gpa_adapt.data.resize_depth_nearest)"
        )
    if not 0 < min_depth < max_depth:
        raise DataError(f"depth range must satisfy 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    if reduction not in ("mean", "none"):
        raise DataError(f"depth_errors reduction must be 'mean' or 'none', got {reduction!r}")
    batch = pred.shape[:-2]
    gt = gt.detach().to(torch.float64)
    pred = pred.detach().to(device=gt.device, dtype=torch.float64)
    mask = depth_valid_mask(gt, min_depth=min_depth, max_depth=max_depth, crop=crop)
    pixels = pred.shape[-2] * pred.shape[-1]
    pred, gt, mask = pred.reshape(-1, pixels), gt.reshape(-1, pixels), mask.reshape(-1, pixels)
    if not bool(torch.isfinite(pred[mask]).all()):
        raise DataError("predicted depth is NaN or infinite at pixels with valid ground truth")
    ratio = depth_scale_ratios(pred, gt, mask, scaling)
    pred = (pred * ratio[:, None]).clamp(min_depth, max_depth)
    per_image = _per_image_errors(pred, gt, mask)
    if reduction == "none":
        return {key: value.reshape(batch) for key, value in per_image.items()}
    has_pixels = mask.any(-1)
    if not bool(has_pixels.any()):
        return {key: torch.tensor(math.nan, dtype=torch.float64) for key in DEPTH_METRICS}
    return {key: value[has_pixels].mean() for key, value in per_image.items()}
