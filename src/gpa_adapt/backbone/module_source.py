"""An ``nn.Module`` as a backbone source: checked, never moved or copied; extra heads dropped in a view.

:func:`without_heads` gives a new top-level object sharing every child with the caller's module, so a
network someone else owns is never edited; :func:`wrap_module` is what :func:`load_backbone` does
with a module source.
"""

from __future__ import annotations

import copy
import logging
from collections.abc import Sequence

import torch
from torch import nn

from gpa_adapt.backbone.checkpoint_files import first_keys
from gpa_adapt.backbone.config import VGGTConfig
from gpa_adapt.backbone.load_report import LoadReport
from gpa_adapt.errors import CheckpointError

__all__ = ["without_heads", "wrap_module"]

logger = logging.getLogger(__name__)

HEADS: tuple[str, ...] = VGGTConfig.HEADS


def wrap_module(
    module: nn.Module, heads: tuple[str, ...], device: str | torch.device, dtype: torch.dtype | None
) -> tuple[nn.Module, LoadReport]:
    """Validate a VGGT-like module as a source; a head-less view when it holds more heads than asked."""
    where = f"module {type(module).__name__}"
    if not isinstance(getattr(module, "aggregator", None), nn.Module):
        raise CheckpointError(f"{where} is not a VGGT: it has no 'aggregator' submodule")
    present = tuple(h for h in HEADS if isinstance(getattr(module, f"{h}_head", None), nn.Module))
    meta = [n for n, t in (*module.named_parameters(), *module.named_buffers()) if t.device.type == "meta"]
    if meta:
        raise CheckpointError(
            f"{where} has tensors on the meta device (weights never loaded): {first_keys(meta)}"
        )
    kept = tuple(h for h in heads if h in present)
    absent = tuple(h for h in heads if h not in present)
    if absent:
        logger.warning("%s lacks requested head(s) %s", where, absent)
    extra = [h for h in present if h not in kept]
    first = next(iter(module.parameters()), None)
    if first is not None and (
        torch.device(device).type != first.device.type or (dtype is not None and dtype != first.dtype)
    ):
        logger.info(
            "%s stays on %s/%s (module sources are never moved or cast)", where, first.device, first.dtype
        )
    model = module
    if extra:
        model = without_heads(module, extra)
        logger.info("%s: returning a view without head(s) %s; the module itself is unchanged", where, extra)
    report = LoadReport(source=where, config_source="module", heads=kept, absent_heads=absent)
    return model, report


def without_heads(module: nn.Module, drop: Sequence[str]) -> nn.Module:
    """A new top-level module sharing all children with ``module``, with ``drop`` heads set to None.

    ``module`` itself is not changed (its attribute dictionaries are copied, not edited), so callers
    can drop heads from a network that someone else owns.
    """
    view = copy.copy(module)
    for attr in ("_parameters", "_buffers", "_modules"):
        view.__dict__[attr] = dict(module.__dict__[attr])
    for head in drop:
        view._modules[f"{head}_head"] = None
    config = getattr(module, "config", None)
    if isinstance(config, VGGTConfig):
        view.__dict__["config"] = config.with_heads([h for h in config.heads if h not in drop])
    return view
