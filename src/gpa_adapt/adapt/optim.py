"""Optimiser and schedule of an adaptation run: AdamW with per-group learning rates, warm-up, cosine."""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from typing import Any

import torch
from torch import nn

from gpa_adapt.adapt.params import match_parameters
from gpa_adapt.errors import ConfigError
from gpa_adapt.recipe import OptimSection

__all__ = ["build_optimizer", "group_parameter_names", "warmup_cosine"]


def warmup_cosine(step: int, warmup: int, total: int, min_ratio: float) -> float:
    """LR factor: linear from ``1/(warmup+1)`` to 1 over ``warmup`` steps, then cosine to ``min_ratio``."""
    if warmup > 0 and step < warmup:
        return (step + 1) / (warmup + 1)
    span = max(total - warmup, 1)
    progress = min(max(step - warmup, 0) / span, 1.0)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def group_parameter_names(
    every: Sequence[str], trainable: Collection[str], optim: OptimSection, fresh: Collection[str] = ()
) -> list[dict[str, Any]]:
    """The optimizer groups of :func:`build_optimizer` by parameter name (also what the memory plan reads).

    Each group is ``{"names", "lr", "weight_decay", "name"}``, in the order AdamW gets them: ``fresh``,
    then ``optim.groups`` (first match wins), then ``default``; empty groups are left out.
    """
    names = [n for n in every if n in trainable]
    trainable = set(names)
    groups: list[dict[str, Any]] = []
    taken = set(fresh) & trainable
    if taken:
        groups.append(
            {
                "names": [n for n in names if n in taken],
                "lr": optim.lr * optim.fresh_lr_scale,
                "weight_decay": optim.weight_decay,
                "name": "fresh",
            }
        )
    for i, group in enumerate(optim.groups):
        matched = match_parameters(every, group.params, f"optim.groups[{i}].params")
        chosen = (matched & trainable) - taken  # frozen matches are simply not optimised
        taken |= chosen
        if chosen:
            wd = optim.weight_decay if group.weight_decay is None else group.weight_decay
            groups.append(
                {
                    "names": [n for n in names if n in chosen],
                    "lr": optim.lr * group.lr_scale,
                    "weight_decay": wd,
                    "name": f"group{i}",
                }
            )
    rest = [n for n in names if n not in taken]
    if rest:
        groups.append({"names": rest, "lr": optim.lr, "weight_decay": optim.weight_decay, "name": "default"})
    return groups


def build_optimizer(
    model: nn.Module, optim: OptimSection, total_steps: int, fresh: Collection[str] = ()
) -> dict[str, Any]:
    """AdamW over the trainable parameters of ``model`` and its per-step LR schedule.

    The trainable parameters named in ``fresh`` (drawn afresh by ``backbone.init``) form the
    ``fresh`` group at ``lr * optim.fresh_lr_scale``; each ``optim.groups`` entry takes the trainable
    parameters its globs match (first group wins) at ``lr * lr_scale``; the rest form the ``default``
    group at ``lr`` (:func:`group_parameter_names`). During the first ``optim.fresh_warmup_steps``
    steps only the ``fresh`` group learns. Returns Lightning's ``{"optimizer", "lr_scheduler"}`` mapping.
    """
    named = dict(model.named_parameters())
    trainable = {n for n, p in named.items() if p.requires_grad}
    if not trainable:
        raise ConfigError("recipe key freeze.train leaves no trainable parameter")
    groups = []
    for group in group_parameter_names(list(named), trainable, optim, fresh):
        params = [named[n] for n in group.pop("names")]
        groups.append({"params": params, **group})
    optimizer = torch.optim.AdamW(groups, lr=optim.lr, betas=tuple(optim.betas), eps=optim.eps)
    hold = optim.fresh_warmup_steps if "fresh" in {g["name"] for g in groups} else 0

    def factor(step: int) -> float:
        return warmup_cosine(step, optim.warmup_steps, total_steps, optim.min_lr_ratio)

    def held(step: int) -> float:
        return 0.0 if step < hold else factor(step)

    lambdas = [factor if g["name"] == "fresh" else held for g in groups]
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambdas)
    return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
