"""Monodepth2 auto-mask: drop pixels better explained by the unwarped source than by the warp."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from gpa_adapt.losses.registry import register_loss_term

if TYPE_CHECKING:
    from gpa_adapt.losses.context import LossContext

__all__ = ["AutoMask"]


@register_loss_term("automask")
class AutoMask(nn.Module):
    """Per-target mask ``(B, T, H, W)``: ``agg_s pe(I_t, I_{s→t}) < agg_s pe(I_t, I_s)``.

    Both sides use the photometric error of the ``photo`` term (without geometric weighting and
    decay, as in Monodepth2) and the configured source aggregation (min by default; Monodepth2's
    ``--avg_reprojection`` likewise averages both). ``noise`` · N(0, 1) is added to the identity
    errors to break ties (Monodepth2: 1e-5). Masked pixels leave the valid set V, which is the
    mask form of Monodepth2's joint minimum. ``enabled: false`` is the "w/o auto-mask" ablation.
    """

    kind = "mask"

    def __init__(self, noise: float = 1e-5) -> None:
        super().__init__()
        self.noise = float(noise)

    def forward(self, ctx: LossContext) -> Tensor:
        reprojection = ctx.aggregate(ctx.photo_error.detach(), ctx.valid)
        identity = ctx.identity_error
        if self.noise > 0:
            identity = identity + self.noise * torch.randn_like(identity)
        identity_value = ctx.aggregate(identity).value
        return reprojection.valid & (reprojection.value < identity_value)

    def extra_repr(self) -> str:
        return f"noise={self.noise}"
