"""Edge-aware smoothness of mean-normalised inverse depth (Monodepth2)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from gpa_adapt.losses.registry import register_loss_term

if TYPE_CHECKING:
    from gpa_adapt.losses.context import LossContext

__all__ = ["EdgeAwareSmoothness", "edge_aware_smoothness"]


def edge_aware_smoothness(disp: Tensor, image: Tensor) -> Tensor:
    """``mean|∂x d*| e^{-mean_c|∂x I|} + mean|∂y d*| e^{-mean_c|∂y I|}`` with ``d* = d / mean(d)``.

    Args:
        disp: ``(..., H, W)`` inverse depth; the mean is taken per image over ``(H, W)``.
        image: ``(..., 3, H, W)`` the matching images.

    Returns:
        Scalar, forward differences, no extra scale in the exponent (Monodepth2).
    """
    disp = disp / (disp.mean(dim=(-2, -1), keepdim=True) + 1e-7)
    dx_d = (disp[..., :, 1:] - disp[..., :, :-1]).abs()
    dy_d = (disp[..., 1:, :] - disp[..., :-1, :]).abs()
    dx_i = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(dim=-3)
    dy_i = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(dim=-3)
    return (dx_d * torch.exp(-dx_i)).mean() + (dy_d * torch.exp(-dy_i)).mean()


@register_loss_term("smooth")
class EdgeAwareSmoothness(nn.Module):
    """``λ_s · L_smooth`` over every frame of the window, on ``disp = 1 / depth`` (0 where depth is 0).

    The paper says "standard edge-aware smoothness prior on inverse depth"; the default
    ``λ_s = 1e-3`` is Monodepth2's ``disparity_smoothness`` (its formula is on normalised inverse
    depth, like here; SC-Depth's 0.1 applies to depth). Single scale: VGGT predicts one resolution.
    ``weight: 0`` is the "w/o smoothness" ablation.
    """

    kind = "scalar"

    def forward(self, ctx: LossContext) -> Tensor:
        depth = ctx.batch.depth
        positive = depth > 0
        disp = torch.where(positive, 1.0 / torch.where(positive, depth, torch.ones_like(depth)), depth * 0)
        return edge_aware_smoothness(disp, ctx.batch.images)
