"""Temporal decay of long-range pairs: ``w_{t,s} = exp(-α (|t - s| - 1))``."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from gpa_adapt.errors import ConfigError
from gpa_adapt.losses.registry import register_loss_term

if TYPE_CHECKING:
    from gpa_adapt.losses.context import LossContext

__all__ = ["TemporalDecay"]


@register_loss_term("decay")
class TemporalDecay(nn.Module):
    """Per-pair weight ``(P,)`` multiplying every pixel cost term of that pair (paper eq. for ``C_s``).

    Adjacent frames get weight 1. The paper gives no ``α``; the default 0.1 keeps the farthest
    source of a 10-frame window at ``exp(-0.8) ≈ 0.45``. Note that the decay acts *inside* the
    per-pixel minimum, exactly as written in the paper, so it lowers the cost of distant sources
    and thus slightly favours them in the selection.
    """

    kind = "weight"

    def __init__(self, alpha: float = 0.1) -> None:
        super().__init__()
        if alpha < 0:
            raise ConfigError(f"loss.terms.decay.alpha must be >= 0, got {alpha}")
        self.alpha = float(alpha)

    def forward(self, ctx: LossContext) -> Tensor:
        return torch.exp(-self.alpha * (ctx.time_gap - 1.0))

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}"
