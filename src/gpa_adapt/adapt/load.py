"""A ``GPAModule`` back from a file: a Lightning ``.ckpt`` or an exported safetensors network.

Separate from :mod:`gpa_adapt.adapt.export` (the file format, which the module itself uses) so that
the imports run one way: ``load`` -> ``module`` -> ``export``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from gpa_adapt.adapt.export import read_embedded_recipe
from gpa_adapt.adapt.module import GPAModule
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
            module = GPAModule.load_from_checkpoint(str(path), map_location="cpu", weights_only=True)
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
