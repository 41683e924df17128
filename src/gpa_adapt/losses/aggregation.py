"""Reduction of per-source costs to one cost per target pixel: min (paper), mean or softmin."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from gpa_adapt.errors import ConfigError
from gpa_adapt.losses.registry import register_loss_term

__all__ = ["AGGREGATION_MODES", "MinSelect"]

AGGREGATION_MODES = ("min", "mean", "softmin")


@register_loss_term("min_select")
class MinSelect(nn.Module):
    """Per-pixel reduction over the valid sources of each target.

    Called as ``agg(cost, valid)`` with ``cost`` ``(B, T, M, H, W)`` (sources padded to ``M``) and
    ``valid`` of the same shape; returns ``(value, any_valid, column)`` with ``value`` ``(B, T, H, W)``
    (0 where no source is valid), ``any_valid`` bool and ``column`` (long, index into ``M`` of the
    selected source, or of the largest softmin weight).

    Modes:
        ``min``: ``min_s C_s`` (paper); gradients reach the winning source only.
        ``mean``: average over valid sources ("mean source aggregation" ablation).
        ``softmin``: ``Σ_s softmax(-C / τ)_s C_s`` over valid sources ("softmin τ=0.02" ablation).
    """

    kind = "aggregation"

    def __init__(self, mode: str = "min", tau: float = 0.02) -> None:
        super().__init__()
        if mode not in AGGREGATION_MODES:
            raise ConfigError(f"loss.aggregation.mode must be one of {AGGREGATION_MODES}, got {mode!r}")
        if tau <= 0:
            raise ConfigError(f"loss.aggregation.tau must be > 0, got {tau}")
        self.mode = mode
        self.tau = float(tau)

    def forward(self, cost: Tensor, valid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        any_valid = valid.any(dim=2)
        masked = cost.masked_fill(~valid, torch.inf)
        best, column = masked.min(dim=2)
        if self.mode == "min":
            value = best
        elif self.mode == "mean":
            count = valid.sum(dim=2).clamp(min=1)
            value = cost.masked_fill(~valid, 0.0).sum(dim=2) / count
        else:
            logits = (-cost / self.tau).masked_fill(~valid, -torch.inf)
            logits = logits.masked_fill(~any_valid[:, :, None], 0.0)
            weights = torch.softmax(logits, dim=2)
            value = (weights * cost.masked_fill(~valid, 0.0)).sum(dim=2)
        value = value.masked_fill(~any_valid, 0.0)
        return value, any_valid, column

    def extra_repr(self) -> str:
        return f"mode={self.mode!r}, tau={self.tau}"
