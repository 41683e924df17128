"""Confidence weighting ``C_t · L`` with the regulariser ``E_V[-log C_t]`` (paper)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from gpa_adapt.errors import ConfigError
from gpa_adapt.losses.registry import register_loss_term

if TYPE_CHECKING:
    from gpa_adapt.losses.context import LossContext

__all__ = ["CONF_ACTIVATIONS", "ConfidenceTerm"]

CONF_ACTIVATIONS = ("identity", "expp1", "sigmoid")


@register_loss_term("conf")
class ConfidenceTerm(nn.Module):
    """Returns the per-target confidence ``C_t`` ``(B, T, H, W)``, or None without ``batch.conf``.

    The loss multiplies the selected reconstruction cost by ``C_t`` and adds
    ``weight · mean_V(-log C_t)`` (``weight`` = ``λ_c``). ``batch.conf`` is read through
    ``activation``: ``"identity"`` (already a confidence, e.g. VGGT's ``C = 1 + exp(x) >= 1``),
    ``"expp1"`` (raw logits -> ``1 + exp(x)``) or ``"sigmoid"`` (logits -> ``C`` in (0, 1)).

    With ``C >= 1`` the optimum per pixel is ``C = max(1, λ_c / L)``: easy pixels get more weight and
    the term is usually negative (not a bug). With a sigmoid-bounded C the optimum is
    ``min(1, λ_c / L)``: hard pixels are down-weighted. The paper gives no ``λ_c``; the default 0.05
    sits between typical converged (~0.03) and unconverged (~0.15) photometric costs so that both
    parameterisations keep a non-trivial optimum.
    """

    kind = "confidence"

    def __init__(self, activation: str = "identity", eps: float = 1e-6) -> None:
        super().__init__()
        if activation not in CONF_ACTIVATIONS:
            raise ConfigError(
                f"loss.terms.conf.activation must be one of {CONF_ACTIVATIONS}, got {activation!r}"
            )
        self.activation = activation
        self.eps = float(eps)

    def forward(self, ctx: LossContext) -> Tensor | None:
        conf = ctx.batch.conf
        if conf is None:
            return None
        conf = conf[:, ctx.pairs.targets]
        if self.activation == "expp1":
            conf = 1.0 + torch.exp(conf)
        elif self.activation == "sigmoid":
            conf = torch.sigmoid(conf)
        return conf.clamp(min=self.eps)

    @staticmethod
    def regulariser(conf: Tensor, valid: Tensor) -> Tensor:
        """``mean_V(-log C)`` over the valid pixels (0 when V is empty)."""
        count = valid.sum().clamp(min=1)
        return torch.where(valid, -torch.log(conf), torch.zeros_like(conf)).sum() / count

    def extra_repr(self) -> str:
        return f"activation={self.activation!r}"
