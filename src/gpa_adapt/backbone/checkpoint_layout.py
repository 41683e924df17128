"""The layout of VGGT checkpoints: key prefix, heads of keys, and the network config in the metadata.

:func:`save_backbone` writes a network as safetensors with its :class:`VGGTConfig` under
:data:`CONFIG_METADATA_KEY`; :func:`read_checkpoint_config` reads that config back (or infers it from
the shapes) without reading weights; :func:`detect_prefix` and :func:`head_of_key` say where a
checkpoint's network lives among its keys. :mod:`gpa_adapt.backbone.loading` builds on them.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from gpa_adapt.backbone.checkpoint_files import (
    first_keys,
    open_tensor_file,
    resolve_checkpoint,
    write_safetensors,
)
from gpa_adapt.backbone.config import VGGTConfig
from gpa_adapt.backbone.config_inference import infer_config
from gpa_adapt.errors import CheckpointError, ConfigError

__all__ = [
    "CONFIG_METADATA_KEY",
    "config_from_metadata",
    "detect_prefix",
    "head_of_key",
    "read_checkpoint_config",
    "save_backbone",
]

CONFIG_METADATA_KEY = "gpa_adapt.config"
"""Safetensors metadata key holding ``VGGTConfig.to_dict()`` as JSON."""

HEADS: tuple[str, ...] = VGGTConfig.HEADS


def detect_prefix(keys: Sequence[str], where: str) -> str:
    """The text before ``aggregator.camera_token`` (``""``, ``"module."``, ``"model."``, ...)."""
    anchor = "aggregator.camera_token"
    prefixes = sorted(
        k[: -len(anchor)] for k in keys if k.endswith(anchor) and (k == anchor or k[-len(anchor) - 1] == ".")
    )
    if not prefixes:
        raise CheckpointError(
            f"{where} is not a VGGT checkpoint: no key {anchor!r} under any prefix "
            f"(first keys: {first_keys(sorted(keys))})"
        )
    if len(prefixes) > 1:
        raise CheckpointError(f"{where} holds several models under prefixes {prefixes}; pass prefix=")
    return prefixes[0]


def head_of_key(key: str) -> str | None:
    """``"depth_head.x.weight"`` -> ``"depth"``; None for keys outside a head (the aggregator)."""
    head = key.split(".", 1)[0]
    return head[: -len("_head")] if head.endswith("_head") and head[: -len("_head")] in HEADS else None


def config_from_metadata(metadata: Mapping[str, str], where: str) -> VGGTConfig | None:
    """The config :func:`save_backbone` stored in safetensors ``metadata``; None when there is none."""
    text = metadata.get(CONFIG_METADATA_KEY)
    if text is None:
        return None
    try:
        return VGGTConfig.from_dict(json.loads(text))
    except (json.JSONDecodeError, ConfigError, TypeError) as err:
        raise CheckpointError(
            f"{where}: metadata {CONFIG_METADATA_KEY!r} is not a valid config: {err}"
        ) from None


def read_checkpoint_config(
    source: str | os.PathLike[str], *, repo_id: str | None = None, revision: str = "main"
) -> VGGTConfig:
    """The network config of a checkpoint without reading its weights (header and metadata only).

    From the safetensors metadata when :func:`save_backbone` wrote it, else inferred from the tensor
    shapes (as :func:`load_backbone` does). Raises :class:`CheckpointError` for unreadable files.
    """
    reader = open_tensor_file(resolve_checkpoint(source, repo_id=repo_id, revision=revision))
    try:
        where = f"checkpoint {reader.path}"
        config = config_from_metadata(getattr(reader, "metadata", {}) or {}, where)
        if config is None:
            shapes = reader.shapes()
            prefix = detect_prefix(list(shapes), where)
            config = infer_config({k[len(prefix) :]: v for k, v in shapes.items() if k.startswith(prefix)})
    finally:
        reader.close()
    return config


def save_backbone(
    model: nn.Module,
    path: str | os.PathLike[str],
    config: VGGTConfig | None = None,
    *,
    metadata: Mapping[str, str] | None = None,
    dtype: torch.dtype | None = None,
) -> int:
    """Save ``model``'s state dict as safetensors with its config in the metadata; returns bytes written.

    ``config`` defaults to ``model.config``; :func:`load_backbone` then needs no config or inference.
    ``metadata`` adds string entries (e.g. the recipe of an adapted network); ``dtype`` stores floating
    tensors in that dtype (e.g. ``torch.float16`` to halve a packaged file). The file is written
    atomically: an existing file is replaced only by a complete one.
    """
    config = config if config is not None else getattr(model, "config", None)
    header = {"format": "pt", **dict(metadata or {})}
    if isinstance(config, VGGTConfig):
        header[CONFIG_METADATA_KEY] = json.dumps(config.to_dict())
    state = model.state_dict()

    def stored(tensor: Tensor) -> Tensor:
        return tensor.to(dtype) if dtype is not None and tensor.is_floating_point() else tensor

    specs = {name: (tuple(t.shape), stored(t).dtype) for name, t in state.items()}
    return write_safetensors(path, specs, lambda name: stored(state[name]), header)
