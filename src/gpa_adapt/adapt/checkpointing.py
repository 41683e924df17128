"""Training checkpoints that survive interruptions: an atomic ``CheckpointIO`` and a save on SIGTERM.

:class:`AtomicCheckpointIO` is the trainer's checkpoint plugin: ``torch.save`` streams into
:func:`gpa_adapt.files.atomic_open`, so ``last.ckpt`` is always a complete checkpoint (the earlier one
until the new one is on disk), a full disk or a file-size limit is a one-line
:class:`~gpa_adapt.errors.OutputError` naming the file, and no second copy of the checkpoint is held
in memory (Lightning's default serialises into a buffer first); checkpoints are read back memory-mapped
(:func:`load_training_checkpoint`), so a resume does not hold the whole file in memory next to the
network it restores.

:class:`CheckpointOnSigterm` completes Lightning's SIGTERM handling: Lightning records the signal and
raises ``SIGTERMException`` at the end of the running training step; this callback then saves the
checkpoint there, so that ``fit --resume`` continues from the step reached.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.plugins.io import TorchCheckpointIO
from lightning.pytorch.utilities.exceptions import SIGTERMException

from gpa_adapt.files import atomic_open

__all__ = ["AtomicCheckpointIO", "CheckpointOnSigterm", "load_training_checkpoint"]


def load_training_checkpoint(path: str | Path, *, weights_only: bool = True) -> dict[str, Any]:
    """A Lightning checkpoint read with ``torch.load(mmap=True)`` onto the CPU.

    Tensors are views of the file's pages: nothing is read until used, parts never used (the
    optimizer moments, when only the weights are wanted) cost no memory, and pages read once are
    page cache that the kernel can drop. Files in the legacy (non-zip) format are read whole.
    """
    try:
        return torch.load(str(path), map_location="cpu", weights_only=weights_only, mmap=True)
    except RuntimeError as err:
        if "mmap" not in str(err):
            raise
        return torch.load(str(path), map_location="cpu", weights_only=weights_only)


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's ``TorchCheckpointIO`` with every save written through the atomic writer."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any = None) -> None:
        if storage_options is not None:
            raise TypeError(
                f"{type(self).__name__}.save_checkpoint takes no storage_options, got {storage_options!r}"
            )
        with atomic_open(Path(path), "wb") as handle:
            torch.save(checkpoint, handle)

    def load_checkpoint(self, path: Any, map_location: Any = None, weights_only: bool | None = None) -> dict:
        """``torch.load`` memory-mapped (:func:`load_training_checkpoint`); a missing file is named.

        ``weights_only`` unless the caller asks otherwise (a checkpoint to resume need not run code).
        """
        if not Path(path).is_file():
            raise FileNotFoundError(f"Checkpoint file not found: {path}")
        return load_training_checkpoint(path, weights_only=weights_only is not False)


class CheckpointOnSigterm(Callback):
    """Save ``path`` when Lightning stops the training loop on SIGTERM (at a step boundary)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.saved = False

    def on_exception(self, trainer: Any, pl_module: Any, exception: BaseException) -> None:
        if isinstance(exception, SIGTERMException):
            trainer.save_checkpoint(str(self.path))
            self.saved = True
