"""torchmetrics ``Metric`` over :func:`gpa_adapt.metrics.depth_errors`, exact under DDP.

Each ``update(pred, gt)`` scores a batch of images (``(..., H, W)``; with ``scaling="sequence"`` one
whole sequence, which shares one scale) and adds the per-image metrics to running sums, with the
count of images that had valid pixels. The states are sums (``dist_reduce_fx="sum"``), so ``compute()``
under DDP is the sum over all ranks divided by the total image count: exactly the mean over every
image of every rank, as on one process (never a mean of per-rank means).
"""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric

from gpa_adapt.errors import DataError
from gpa_adapt.metrics.depth import DEPTH_CROPS, DEPTH_METRICS, DEPTH_SCALINGS, depth_errors

__all__ = ["DepthErrors"]


class DepthErrors(Metric):
    """Mean per-image ``abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3`` over every image updated.

    Arguments as :func:`gpa_adapt.metrics.depth_errors`. ``compute()`` also returns ``images`` (how many
    images had valid ground truth); the metrics are NaN while that is 0.
    """

    is_differentiable = False
    higher_is_better = None
    full_state_update = False

    def __init__(
        self,
        *,
        min_depth: float = 1e-3,
        max_depth: float = 80.0,
        scaling: str = "median",
        crop: str | None = None,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        if scaling not in DEPTH_SCALINGS:
            raise DataError(f"depth scaling must be one of {DEPTH_SCALINGS}, got {scaling!r}")
        if crop is not None and crop not in DEPTH_CROPS:
            raise DataError(f"depth crop must be None or one of {sorted(DEPTH_CROPS)}, got {crop!r}")
        self.min_depth, self.max_depth, self.scaling, self.crop = min_depth, max_depth, scaling, crop
        zeros = torch.zeros(len(DEPTH_METRICS), dtype=torch.float64)
        self.add_state("sums", default=zeros, dist_reduce_fx="sum")
        self.add_state("images", default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred: Tensor, gt: Tensor) -> None:
        per_image = depth_errors(
            pred,
            gt,
            min_depth=self.min_depth,
            max_depth=self.max_depth,
            scaling=self.scaling,
            crop=self.crop,
            reduction="none",
        )
        values = torch.stack([per_image[key].reshape(-1) for key in DEPTH_METRICS], -1).to(self.sums)
        scored = torch.isfinite(values).all(-1)
        self.sums += values[scored].sum(0)
        self.images += scored.sum()

    def compute(self) -> dict[str, Tensor]:
        means = self.sums / self.images
        out = {key: means[i] for i, key in enumerate(DEPTH_METRICS)}
        out["images"] = self.images.clone()
        return out
