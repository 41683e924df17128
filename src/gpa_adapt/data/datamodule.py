"""Lightning data module serving windows of video sequences for training, validation and prediction.

Splits are by sequence: each split is a list of sequence specs (paths, ``layout:path?k=v`` strings,
option mappings or sequence objects). All of them are opened and checked in the main process in
:meth:`VideoWindowDataModule.setup` (missing files, bad calibration, too-short sequences fail there,
before any worker starts). Training draws a fixed number of random windows per epoch (uniform over
all window positions of all training sequences) from a generator seeded with ``(seed, epoch)``, so a
run is reproducible whatever the number of workers, and a run resumed from a checkpoint taken in the
middle of an epoch continues with the epoch's next window (the module's ``state_dict`` holds how many
windows of the epoch were trained on; one process only: under DDP an epoch restarts, as Lightning
warns); validation and prediction use ordered overlapping windows. Workers are forked processes;
each opens its own video decoders. (Do not call
``cv2.setNumThreads`` in a ``worker_init_fn``: in a forked worker it waits forever on the thread pool
inherited from the parent.)

Batches are mappings that :class:`gpa_adapt.GPALoss` reads directly: ``images`` ``(B, S, 3, H, W)``,
``intrinsics`` ``(B, 3, 3)``, ``poses`` ``(B, S, 4, 4)`` GT relative to each window's first frame (only
when every sample has GT), ``frame_ids`` ``(B, S)``, ``timestamps`` ``(B, S)`` float64 and ``sequence``
``(B,)``, the index of the sample's sequence in its split.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Mapping
from collections.abc import Sequence as SequenceABC
from os import PathLike
from typing import Any

import lightning as L
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from gpa_adapt.data.sequence import FrameSequence, SequenceSpec, open_sequence
from gpa_adapt.data.transforms import WindowAugment
from gpa_adapt.data.windows import WindowReader, check_window_fits, window_span, window_starts
from gpa_adapt.errors import ConfigError, DataError

__all__ = ["RandomWindowSampler", "VideoWindowDataModule", "WindowDataset", "collate_windows"]

_NOT_RESUMABLE = r"You're resuming from a checkpoint that ended before the epoch ended"

WindowKey = tuple[int, int, int]
"""``(sequence index, first frame, augmentation seed)``: what a sampler hands the dataset."""


class WindowDataset(Dataset):
    """Windows of a list of opened sequences, addressed by :data:`WindowKey` tuples.

    Args:
        sequences: opened sequences.
        reader: how to read, resize and augment a window.
        keys: the keys of an ordered split (``dataset[i]`` then reads ``keys[i]``); None for a split
            served by a :class:`RandomWindowSampler`, which passes keys directly.
    """

    def __init__(
        self, sequences: SequenceABC[FrameSequence], reader: WindowReader, keys: list[WindowKey] | None = None
    ) -> None:
        self.sequences = list(sequences)
        self.reader = reader
        self.keys = keys

    def __len__(self) -> int:
        if self.keys is None:
            raise TypeError("a random-window dataset has no length; its sampler sets the epoch size")
        return len(self.keys)

    def __getitem__(self, item: int | WindowKey) -> dict[str, Any]:
        key = self.keys[item] if isinstance(item, int) and self.keys is not None else item
        seq_index, start, aug_seed = key
        generator = None
        if self.reader.augment is not None:
            generator = torch.Generator().manual_seed(int(aug_seed))
        window = self.reader.read(self.sequences[seq_index], int(start), generator)
        window["sequence"] = torch.tensor(seq_index, dtype=torch.int64)
        return window


class RandomWindowSampler(Sampler[WindowKey]):
    """``windows_per_epoch`` random window keys per epoch, uniform over all valid window positions.

    The draws depend only on ``(seed, epoch)``; Lightning calls :meth:`set_epoch` before each epoch,
    and iterating without it advances the epoch by one. :meth:`resume_at` makes the next iteration of
    an epoch skip the windows a checkpointed run had already trained on.
    """

    def __init__(
        self, lengths: SequenceABC[int], window: int, step: int, windows_per_epoch: int, seed: int = 0
    ) -> None:
        if windows_per_epoch < 1:
            raise ConfigError(f"windows_per_epoch must be positive, got {windows_per_epoch}")
        span = window_span(window, step)
        counts = torch.tensor([max(0, n - span + 1) for n in lengths], dtype=torch.int64)
        if counts.sum() == 0:
            raise DataError(f"no training sequence is long enough for a window spanning {span} frames")
        self.offsets = torch.cumsum(counts, 0) - counts
        self.total = int(counts.sum())
        self.windows_per_epoch = windows_per_epoch
        self.seed = seed
        self.epoch = 0
        self._explicit_epoch = False
        self._resume: tuple[int, int] | None = None

    def resume_at(self, epoch: int, windows_done: int) -> None:
        """The next iteration of ``epoch`` starts after its first ``windows_done`` draws."""
        self._resume = (int(epoch), int(windows_done))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        self._explicit_epoch = True

    def __len__(self) -> int:
        return self.windows_per_epoch

    def __iter__(self) -> Iterator[WindowKey]:
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        flat = torch.randint(self.total, (self.windows_per_epoch,), generator=generator)
        aug_seeds = torch.randint(2**62, (self.windows_per_epoch,), generator=generator)
        seq_index = torch.searchsorted(self.offsets, flat, right=True) - 1
        starts = flat - self.offsets[seq_index]
        keys = list(zip(seq_index.tolist(), starts.tolist(), aug_seeds.tolist()))
        if self._resume is not None and self._resume[0] == self.epoch:
            keys = keys[self._resume[1] :]
        self._resume = None
        if not self._explicit_epoch:
            self.epoch += 1
        self._explicit_epoch = False
        return iter(keys)


def collate_windows(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack window mappings into a batch; ``poses`` only when every sample has them."""
    batch = {
        key: torch.stack([s[key] for s in samples])
        for key in ("images", "intrinsics", "frame_ids", "timestamps", "sequence")
    }
    if all("poses" in s for s in samples):
        batch["poses"] = torch.stack([s["poses"] for s in samples])
    return batch


def _describe(spec: Any) -> str:
    if isinstance(spec, Mapping):
        return str(spec.get("path", spec.get("source", spec)))
    name = getattr(spec, "name", None)
    return str(name) if name is not None and not isinstance(spec, str | PathLike) else str(spec)


def _spec_list(specs: Any, split: str) -> list[SequenceSpec]:
    if specs is None:
        return []
    if isinstance(specs, str | Mapping) or callable(getattr(specs, "frame", None)):
        return [specs]
    try:
        return list(specs)
    except TypeError as err:
        raise ConfigError(f"{split} must be a list of sequence specs, got {type(specs).__name__}") from err


class VideoWindowDataModule(L.LightningDataModule):
    """Windows of unlabeled video for :class:`~gpa_adapt.GPAModule` (see the module docstring).

    Args:
        train, val, predict: lists of sequence specs per split.
        window: frames per window S (the paper uses 10).
        step: gap between frames of a window.
        stride: gap between ordered window starts for val/predict (default half the window span).
        resize: ``(H, W)``, ``"keep_aspect"`` or None; the paper resizes to ``(518, 518)``.
        mode: ``"resize" | "crop" | "pad"``.
        batch_size: windows per batch.
        windows_per_epoch: random training windows per epoch.
        augment: training augmentation (:class:`~gpa_adapt.data.transforms.WindowAugment`, a mapping of
            its fields, True for defaults, None/False for none). Val/predict are never augmented.
        seed: seed of the training window draws and augmentations.
        num_workers: data-loader worker processes.
        pin_memory: pin batches in page-locked memory (default: when CUDA is available).
        open_options: options passed to :func:`~gpa_adapt.data.open_sequence` for every spec.
    """

    def __init__(
        self,
        train: Any = None,
        val: Any = None,
        predict: Any = None,
        *,
        window: int = 10,
        step: int = 1,
        stride: int | None = None,
        resize: Any = (518, 518),
        mode: str = "resize",
        batch_size: int = 1,
        windows_per_epoch: int = 1000,
        augment: Any = True,
        seed: int = 0,
        num_workers: int = 0,
        pin_memory: bool | None = None,
        open_options: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        if batch_size < 1:
            raise ConfigError(f"batch_size must be positive, got {batch_size}")
        if num_workers < 0:
            raise ConfigError(f"num_workers must be >= 0, got {num_workers}")
        self.specs = {
            "train": _spec_list(train, "train"),
            "val": _spec_list(val, "val"),
            "predict": _spec_list(predict, "predict"),
        }
        self.window, self.step, self.stride = window, step, stride
        self.batch_size, self.windows_per_epoch, self.seed = batch_size, windows_per_epoch, seed
        self.num_workers = num_workers
        self.pin_memory = torch.cuda.is_available() if pin_memory is None else pin_memory
        self.open_options = dict(open_options or {})
        self.augment = WindowAugment.from_config(augment)
        self.train_reader = WindowReader(window, step, resize, mode, augment=self.augment)
        self.eval_reader = WindowReader(window, step, resize, mode)
        self.sequences: dict[str, list[FrameSequence]] = {}
        self._resume: tuple[int, int] | None = None

    def state_dict(self) -> dict[str, Any]:
        """Where training is in its epoch (saved in Lightning checkpoints): ``{"epoch", "windows_done"}``.

        Empty outside a single-process fit (DDP shards and shuffles the windows; its epochs restart).
        """
        trainer = self.trainer
        if trainer is None or trainer.world_size > 1 or not trainer.training:
            return {}
        done = trainer.fit_loop.epoch_loop.batch_progress.current.processed
        return {"epoch": int(trainer.current_epoch), "windows_done": int(done) * self.batch_size}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Resume the saved epoch after its trained windows (called by Lightning before the loaders).

        Lightning's warning that a plain ``DataLoader`` cannot resume mid-epoch is then moot; it is
        silenced for this process.
        """
        if state_dict:
            self._resume = (int(state_dict["epoch"]), int(state_dict["windows_done"]))
            warnings.filterwarnings("ignore", message=_NOT_RESUMABLE)

    def _open_split(self, split: str) -> list[FrameSequence]:
        if split not in self.sequences:
            opened = []
            for i, spec in enumerate(self.specs[split]):
                try:
                    sequence = (
                        open_sequence(spec, **self.open_options) if self.open_options else open_sequence(spec)
                    )
                    check_window_fits(sequence, self.window, self.step)
                except DataError as err:
                    raise DataError(f"{split} sequence {i} ({_describe(spec)}): {err}") from err
                opened.append(sequence)
            self.sequences[split] = opened
        return self.sequences[split]

    def setup(self, stage: str | None = None) -> None:
        """Open and validate the sequences of the splits ``stage`` needs (all splits when None)."""
        splits = {"fit": ("train", "val"), "validate": ("val",), "test": ("val",), "predict": ("predict",)}
        for split in splits.get(stage or "", ("train", "val", "predict")):
            self._open_split(split)

    def _loader(self, dataset: Dataset, sampler: Sampler | None) -> DataLoader:
        return DataLoader(
            dataset,
            batch_size=self.batch_size,
            sampler=sampler,
            shuffle=False,
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            collate_fn=collate_windows,
            persistent_workers=self.num_workers > 0,
        )

    def ordered_keys(self, split: str) -> list[WindowKey]:
        """The ``(sequence, start, 0)`` keys of the ``"val"`` or ``"predict"`` split, in batch order."""
        sequences = self._open_split(split)
        if not sequences:
            raise ConfigError(f"VideoWindowDataModule has no {split} sequences")
        return [
            (i, start, 0)
            for i, sequence in enumerate(sequences)
            for start in window_starts(len(sequence), self.window, self.step, self.stride)
        ]

    def _ordered(self, split: str) -> DataLoader:
        keys = self.ordered_keys(split)
        return self._loader(WindowDataset(self.sequences[split], self.eval_reader, keys), None)

    def train_dataloader(self) -> DataLoader:
        sequences = self._open_split("train")
        if not sequences:
            raise ConfigError("VideoWindowDataModule has no train sequences")
        sampler = RandomWindowSampler(
            [len(s) for s in sequences], self.window, self.step, self.windows_per_epoch, self.seed
        )
        if self._resume is not None:
            sampler.resume_at(*self._resume)
            self._resume = None
        return self._loader(WindowDataset(sequences, self.train_reader), sampler)

    def val_dataloader(self) -> DataLoader | list[DataLoader]:
        """Ordered validation windows; an empty list (no validation) when there are no val sequences."""
        return self._ordered("val") if self.specs["val"] else []

    def predict_dataloader(self) -> DataLoader:
        return self._ordered("predict")
