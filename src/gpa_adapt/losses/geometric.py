"""Cross-view depth consistency (SC-Depth): ``|D_t^s - D_s'| / (D_t^s + D_s')`` per pixel."""

from __future__ import annotations

from typing import TYPE_CHECKING

from torch import Tensor, nn

from gpa_adapt.losses.registry import register_loss_term

if TYPE_CHECKING:
    from gpa_adapt.losses.context import LossContext

__all__ = ["GeometricTerm"]


@register_loss_term("geo")
class GeometricTerm(nn.Module):
    """Per-source depth inconsistency ``L_geo^(s)`` in [0, 1], weighted by ``λ_geo`` (its ``weight``).

    ``D_t^s`` is the depth of the target point in the source camera, ``D_s'`` the source depth
    sampled at its projection (see :mod:`gpa_adapt.geometry.warp`). The paper does not give
    ``λ_geo``; the default 0.1 is sc_depth_pl's ``geometry_weight`` (its setting also detaches the
    ``1 - geo`` weight, as the ``photo`` term does by default). ``weight: 0`` is the
    "w/o depth consistency" ablation.
    """

    kind = "pixel"

    def forward(self, ctx: LossContext) -> Tensor:
        return ctx.geo_diff
