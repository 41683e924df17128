"""A ``GPAModule`` back from a file: a Lightning ``.ckpt`` or an exported safetensors network.

Separate from :mod:`gpa_adapt.adapt.export` (the file format, which the module itself uses) so that
the imports run one way: ``load`` -> ``module`` -> ``export``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from gpa_adapt.adapt.checkpointing import load_training_checkpoint
from gpa_adapt.adapt.export import read_embedded_recipe
from gpa_adapt.adapt.module import GPAModule
from gpa_adapt.backbone import VGGTConfig, empty_vggt
from gpa_adapt.errors import CheckpointError
from gpa_adapt.recipe import load_recipe

__all__ = ["load_module"]


def _checkpoint_file(path: Path) -> Path:
    """``path`` itself when it is a file; a clear error for a missing path or a folder without one."""
    if path.is_file():
        return path
    if path.is_dir():
        candidates = sorted([*path.glob("*.safetensors"), *path.glob("*.ckpt")])
        listing = ", ".join(p.name for p in candidates[:5]) or "none"
        raise CheckpointError(
            f"checkpoint {path} is a folder; pass a .safetensors or .ckpt file inside it"
            f" (found there: {listing})"
        )
    raise CheckpointError(f"checkpoint {path} does not exist")


def load_module(path: str | os.PathLike[str], overrides: Sequence[str] = ()) -> GPAModule:
    """A ``GPAModule`` from a Lightning ``.ckpt`` (read with ``weights_only``) or an exported file.

    ``overrides`` are recipe dot-list overrides applied to the embedded recipe
    (``heads.mode=vggt``). Anything unreadable — missing, a folder, truncated, a pickle that needs code
    to load — is a :class:`CheckpointError` naming the file; nothing in it is ever executed.
    """
    path = _checkpoint_file(Path(path))
    if path.suffix == ".ckpt":
        try:
            module = _from_lightning_checkpoint(path)
        except CheckpointError:
            raise
        except Exception as err:  # UnpicklingError, zip/stream errors, missing keys, ...
            reason = " ".join(str(err).split()[:40]) or type(err).__name__
            raise CheckpointError(
                f"cannot load Lightning checkpoint {path}: {type(err).__name__}: {reason}"
            ) from None
        if overrides:
            module.recipe = load_recipe(module.recipe, overrides, check_components=False)
        return module
    embedded = read_embedded_recipe(path)
    recipe = load_recipe(embedded if embedded is not None else None, overrides, check_components=False)
    return GPAModule.from_exported(path, recipe)


def _from_lightning_checkpoint(path: Path) -> GPAModule:
    """The module of a training checkpoint without reading the optimizer state it also holds.

    The file is memory-mapped (:func:`~gpa_adapt.adapt.checkpointing.load_training_checkpoint`) and
    the network built without weights (:func:`~gpa_adapt.backbone.empty_vggt`), so its parameters
    are the file's own pages: exporting a VGGT-1B checkpoint of 11 GB (weights and AdamW moments)
    holds about one copy of the weights instead of the whole file plus a randomly initialised network.
    """
    checkpoint = load_training_checkpoint(path)
    hparams = checkpoint.get("hyper_parameters") or {}
    if "vggt_config" not in hparams or "state_dict" not in checkpoint:
        raise CheckpointError(
            f"{path} is not a gpa-adapt training checkpoint (no hyper_parameters.vggt_config or state_dict)"
        )
    network = empty_vggt(VGGTConfig.from_dict(hparams["vggt_config"]))
    module = GPAModule(hparams.get("recipe"), model=network)
    module.load_state_dict(checkpoint["state_dict"], strict=True, assign=True)
    module.on_load_checkpoint(checkpoint)
    module._rng_state_to_restore = None  # no training continues from a loaded module
    return module
