"""Photometric reconstruction error: 0.85 · SSIM dissimilarity + 0.15 · L1 (Monodepth2).

SSIM uses a 3x3 box window (mean filter) on reflection-padded inputs, ``C1 = 0.01²``,
``C2 = 0.03²`` (images in [0, 1]) and the dissimilarity ``clamp((1 - SSIM) / 2, 0, 1)``; both parts
are averaged over the colour channels, giving one value per pixel. kornia's ``ssim_loss`` uses a
Gaussian window, so it is not used here.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch.nn.functional as F
from torch import Tensor, nn

from gpa_adapt.errors import ConfigError
from gpa_adapt.losses.registry import register_loss_term

if TYPE_CHECKING:
    from gpa_adapt.losses.context import LossContext

__all__ = ["PhotometricTerm", "photometric_error", "ssim_dissimilarity"]

_C1 = 0.01**2
_C2 = 0.03**2


def _box3(x: Tensor) -> Tensor:
    """3x3 mean (valid region) as two separable shifted sums: exact, and much faster than
    ``avg_pool2d`` on CPU for many channels."""
    rows = x[..., :-2, :] + x[..., 1:-1, :] + x[..., 2:, :]
    return (rows[..., :-2] + rows[..., 1:-1] + rows[..., 2:]) * (1.0 / 9.0)


def ssim_dissimilarity(x: Tensor, y: Tensor) -> Tensor:
    """Per-pixel, per-channel ``clamp((1 - SSIM) / 2, 0, 1)`` of images ``(..., C, H, W)``."""
    lead = x.shape[:-3]
    # Reflection padding commutes with pointwise products, so pad once and square the padded maps.
    xp = F.pad(x.reshape(-1, *x.shape[-3:]), (1, 1, 1, 1), mode="reflect")
    yp = F.pad(y.reshape(-1, *y.shape[-3:]), (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = _box3(xp), _box3(yp)
    xx, yy, xy = _box3(xp * xp), _box3(yp * yp), _box3(xp * yp)
    mu_xy = mu_x * mu_y
    mu_sq = mu_x * mu_x + mu_y * mu_y
    num = (2 * mu_xy + _C1) * (2 * (xy - mu_xy) + _C2)
    den = (mu_sq + _C1) * (xx + yy - mu_sq + _C2)
    out = ((1 - num / den) / 2).clamp(0.0, 1.0)
    return out.reshape(*lead, *out.shape[-3:])


def photometric_error(a: Tensor, b: Tensor, ssim_weight: float = 0.85) -> Tensor:
    """``ssim_weight · SSIM-dissim + (1 - ssim_weight) · L1``, channel mean, ``(..., H, W)``.

    ``ssim_weight=0`` is the "L1 only" ablation (the SSIM branch is then skipped).
    """
    l1 = (a - b).abs().mean(dim=-3)
    if ssim_weight == 0:
        return l1
    return ssim_weight * ssim_dissimilarity(a, b).mean(dim=-3) + (1 - ssim_weight) * l1


@register_loss_term("photo")
class PhotometricTerm(nn.Module):
    """Per-source photometric cost ``L_photo^(s) · (1 - L_geo^(s))`` (paper, geometric weighting).

    Options:
        ssim_weight: SSIM share (0.85, Monodepth2); 0 gives the L1-only ablation. The auto-mask
            uses the same photometric error, so both compare like with like.
        geometric_weighting: multiply by ``1 - geo`` (paper); False is the "w/o geometric
            weighting" ablation.
        detach_geometric_weight: stop gradients through ``1 - geo`` (True, as sc_depth_pl). The
            paper is silent; without the detach the product rewards *increasing* the depth
            inconsistency (d/d geo = -photo), working against the ``geo`` term.
    """

    kind = "pixel"

    def __init__(
        self,
        ssim_weight: float = 0.85,
        geometric_weighting: bool = True,
        detach_geometric_weight: bool = True,
    ) -> None:
        super().__init__()
        if not 0.0 <= float(ssim_weight) <= 1.0:
            raise ConfigError(f"loss.terms.photo.ssim_weight must be in [0, 1], got {ssim_weight}")
        self.ssim_weight = float(ssim_weight)
        self.geometric_weighting = bool(geometric_weighting)
        self.detach_geometric_weight = bool(detach_geometric_weight)

    def forward(self, ctx: LossContext) -> Tensor:
        error = ctx.photo_error
        if not self.geometric_weighting:
            return error
        geo = ctx.geo_diff.detach() if self.detach_geometric_weight else ctx.geo_diff
        return error * (1.0 - geo)

    def extra_repr(self) -> str:
        return (
            f"ssim_weight={self.ssim_weight}, geometric_weighting={self.geometric_weighting}, "
            f"detach_geometric_weight={self.detach_geometric_weight}"
        )
