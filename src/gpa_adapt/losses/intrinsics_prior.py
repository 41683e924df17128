"""Weak prior pulling predicted intrinsics toward the data set's calibration."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from gpa_adapt.losses.registry import register_loss_term

if TYPE_CHECKING:
    from gpa_adapt.losses.context import LossContext

__all__ = ["IntrinsicsPrior"]


@register_loss_term("intrinsics")
class IntrinsicsPrior(nn.Module):
    """``mean(|Δfx|/W + |Δfy|/H + |Δcx|/W + |Δcy|/H) / 4`` of ``pred_intrinsics`` vs ``intrinsics``.

    Normalising by the image size makes the value resolution-independent. ``pred_intrinsics`` may
    be ``(B, 3, 3)`` (scene level, as in the paper) or ``(B, S, 3, 3)``; without it the term returns
    None (contributes 0, ``parts['intrinsics_active']`` is 0).
    """

    kind = "scalar"

    def forward(self, ctx: LossContext) -> Tensor | None:
        pred = ctx.batch.pred_intrinsics
        if pred is None:
            return None
        height, width = ctx.batch.images.shape[-2:]
        scale = pred.new_tensor([width, height, width, height])
        ref = ctx.batch.intrinsics

        def params(K: Tensor) -> Tensor:
            return torch.stack([K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]], dim=-1)

        return ((params(pred) - params(ref)).abs() / scale).mean()
