"""Adapted networks as files: safetensors with the recipe embedded, and the recipe read back.

:func:`export_network` writes through the backbone's own writer
(:func:`gpa_adapt.backbone.save_backbone`: VGGT's keys, the network config in the metadata, atomic),
adding the recipe under :data:`RECIPE_METADATA_KEY`, so :func:`gpa_adapt.backbone.load_backbone`
and VGGT-style loaders read the file and :func:`gpa_adapt.adapt.load_module` rebuilds the same
``GPAModule``. The file format only: this module knows no ``GPAModule`` (which imports it).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from torch import nn

from gpa_adapt.backbone import save_backbone
from gpa_adapt.errors import CheckpointError
from gpa_adapt.recipe import Recipe, recipe_to_dict

__all__ = ["RECIPE_METADATA_KEY", "export_network", "read_embedded_recipe"]

RECIPE_METADATA_KEY = "gpa_adapt.recipe"
"""Safetensors metadata key holding the recipe (JSON) an exported network was adapted with."""


def export_network(
    model: nn.Module, recipe: Recipe, path: str | os.PathLike[str], *, overwrite: bool = False
) -> Path:
    """Write ``model`` as safetensors with ``recipe`` in the metadata; an existing file is kept unless
    ``overwrite`` (and is only ever replaced by a complete file)."""
    target = Path(path)
    if target.exists() and not overwrite:
        raise CheckpointError(f"{target} already exists; pass overwrite=True (or --overwrite) to replace it")
    if target.is_dir():
        raise CheckpointError(f"{target} is a folder; give the path of the .safetensors file to write")
    save_backbone(model, target, metadata={RECIPE_METADATA_KEY: json.dumps(recipe_to_dict(recipe))})
    return target


def read_embedded_recipe(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The recipe stored in an exported checkpoint's metadata, or None for other files.

    A truncated or corrupt safetensors file is a :class:`CheckpointError` naming the file.
    """
    if Path(path).suffix != ".safetensors":
        return None
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata() or {}
    except Exception as err:  # safetensors raises its own SafetensorError as well as OSError
        reason = " ".join(str(err).split()) or type(err).__name__
        raise CheckpointError(
            f"cannot read checkpoint {path}: {reason} (truncated or not a safetensors file?)"
        ) from None
    text = metadata.get(RECIPE_METADATA_KEY)
    if not text:
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise CheckpointError(
            f"checkpoint {path}: metadata {RECIPE_METADATA_KEY!r} is not JSON: {err}"
        ) from None
