"""Windows of S frames cut from a sequence: ordered (inference, validation) or chosen at random (training).

A window starting at frame ``start`` with step ``k`` holds frames ``start, start + k, ...,
start + (S - 1) k`` and is returned as a mapping:

- ``images``: ``(S, 3, H, W)`` float32 RGB in ``[0, 1]`` at the requested size,
- ``intrinsics``: ``(3, 3)`` float32, for the resized/cropped/padded frames,
- ``poses``: ``(S, 4, 4)`` float32 GT camera-to-world relative to the window's first frame
  (``poses[0]`` = identity; computed in float64 first); absent when the sequence has no GT,
- ``frame_ids``: ``(S,)`` int64 frame indices in the sequence,
- ``timestamps``: ``(S,)`` float64 seconds.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

from gpa_adapt.data.sequence import FrameSequence, SequenceSpec, open_sequence
from gpa_adapt.data.transforms import GeometryPlan, WindowAugment, plan_geometry
from gpa_adapt.errors import ConfigError, DataError
from gpa_adapt.geometry.se3 import relative_to_first

__all__ = ["WindowReader", "check_window_fits", "window_span", "window_starts", "windows"]


def window_span(window: int, step: int) -> int:
    """Number of consecutive sequence frames a window of ``window`` frames with ``step`` covers."""
    return (window - 1) * step + 1


def _check_window_args(window: int, step: int) -> None:
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ConfigError(f"window (frames per window) must be a positive integer, got {window!r}")
    if not isinstance(step, int) or step < 1:
        raise ConfigError(f"window step must be a positive integer, got {step!r}")


def check_window_fits(sequence: FrameSequence, window: int, step: int = 1) -> None:
    """DataError (stating both lengths) when ``sequence`` is shorter than one window."""
    _check_window_args(window, step)
    span = window_span(window, step)
    if len(sequence) < span:
        raise DataError(
            f"sequence {getattr(sequence, 'name', '?')!r} has {len(sequence)} frames but a window of"
            f" {window} frames with step {step} needs {span}"
        )


def window_starts(
    num_frames: int, window: int, step: int = 1, stride: int | None = None, cover_end: bool = True
) -> list[int]:
    """First frames of ordered windows.

    Args:
        num_frames: frames in the sequence.
        window, step: frames per window and the gap between them.
        stride: frames between consecutive window starts (default ``max(1, span // 2)``: half overlap).
        cover_end: add a last window ending on the last frame when the stride would leave frames out.
    """
    _check_window_args(window, step)
    span = window_span(window, step)
    if stride is None:
        stride = max(1, span // 2)
    if not isinstance(stride, int) or stride < 1:
        raise ConfigError(f"window stride must be a positive integer, got {stride!r}")
    if num_frames < span:
        return []
    starts = list(range(0, num_frames - span + 1, stride))
    if cover_end and starts[-1] + span < num_frames:
        starts.append(num_frames - span)
    return starts


class WindowReader:
    """Reads one window of a sequence, resizes it and (optionally) augments it.

    Args:
        window: frames per window (S).
        step: gap between the frames of a window.
        resize, mode, width, multiple: output geometry, see :func:`~gpa_adapt.data.transforms.plan_geometry`.
        augment: photometric/flip augmentation, or None.
    """

    def __init__(
        self,
        window: int = 10,
        step: int = 1,
        resize: Any = None,
        mode: str = "resize",
        *,
        width: int = 518,
        multiple: int = 14,
        augment: WindowAugment | None = None,
    ) -> None:
        _check_window_args(window, step)
        self.window, self.step = window, step
        self.resize, self.mode, self.width, self.multiple = resize, mode, width, multiple
        self.augment = augment
        # validate resize/mode now (ConfigError at construction) rather than on the first window
        plan_geometry((self.multiple * 10, self.width), resize, mode, width=width, multiple=multiple)
        self._plans: dict[tuple[int, int], GeometryPlan] = {}

    def plan(self, source_hw: tuple[int, int]) -> GeometryPlan:
        """The (cached) geometry plan for frames of ``source_hw``."""
        key = (int(source_hw[0]), int(source_hw[1]))
        if key not in self._plans:
            self._plans[key] = plan_geometry(
                key, self.resize, self.mode, width=self.width, multiple=self.multiple
            )
        return self._plans[key]

    def frame_ids(self, start: int) -> torch.Tensor:
        return torch.arange(start, start + self.window * self.step, self.step, dtype=torch.int64)

    def _images(self, sequence: FrameSequence, ids: list[int]) -> tuple[torch.Tensor, GeometryPlan]:
        frame_array = getattr(sequence, "frame_array", None)  # the ArrayFrameSequence fast path
        if frame_array is not None:
            arrays = [frame_array(i) for i in ids]
            plan = self.plan(arrays[0].shape[:2])
            stacked = np.stack(
                [plan.apply_array(_same_size(a, arrays[0], sequence, i)) for a, i in zip(arrays, ids)]
            )
            images = torch.from_numpy(stacked).permute(0, 3, 1, 2).float().div_(255.0)
            return images, plan
        frames = [sequence.frame(i) for i in ids]
        for frame, i in zip(frames, ids):
            _same_size(frame.permute(1, 2, 0), frames[0].permute(1, 2, 0), sequence, i)
        plan = self.plan(tuple(frames[0].shape[-2:]))
        return plan.apply_tensor(torch.stack(frames).float()), plan

    def read(
        self, sequence: FrameSequence, start: int, generator: torch.Generator | None = None
    ) -> dict[str, Any]:
        """The window of ``sequence`` starting at frame ``start`` (see the module docstring)."""
        frame_ids = self.frame_ids(start)
        if start < 0 or int(frame_ids[-1]) >= len(sequence):
            raise IndexError(
                f"window at frame {start} ({self.window} frames, step {self.step}) does not fit sequence "
                f"{getattr(sequence, 'name', '?')!r} of {len(sequence)} frames"
            )
        ids = frame_ids.tolist()
        images, plan = self._images(sequence, ids)
        K = torch.as_tensor(sequence.K, dtype=torch.float64)
        window: dict[str, Any] = {
            "images": images,
            "intrinsics": plan.intrinsics(K).float(),
            "frame_ids": frame_ids,
            "timestamps": torch.as_tensor(sequence.timestamps, dtype=torch.float64)[frame_ids],
        }
        gt = sequence.gt_poses
        if gt is not None:
            poses = torch.as_tensor(gt, dtype=torch.float64)[frame_ids]
            relative = relative_to_first(poses)
            relative[0] = torch.eye(4, dtype=torch.float64)  # exact, not inv(P) @ P up to rounding
            window["poses"] = relative.float()
        if self.augment is not None:
            if generator is None:
                raise ValueError("an augmenting WindowReader needs a torch.Generator")
            window = self.augment(window, generator)
        return window


def _same_size(image: Any, first: Any, sequence: FrameSequence, index: int) -> Any:
    if tuple(image.shape) != tuple(first.shape):
        raise DataError(
            f"frame {index} of sequence {getattr(sequence, 'name', '?')!r} has shape {tuple(image.shape)}, "
            f"expected {tuple(first.shape)} like the window's first frame"
        )
    return image


def windows(
    sequence: SequenceSpec,
    window: int = 10,
    stride: int | None = None,
    step: int = 1,
    resize: Any = None,
    mode: str = "resize",
    *,
    cover_end: bool = True,
    width: int = 518,
    multiple: int = 14,
) -> Iterator[dict[str, Any]]:
    """Ordered overlapping windows of ``sequence`` (an object or anything :func:`open_sequence` takes).

    Args:
        window: frames per window S.
        stride: frames between window starts (default half the window span).
        step: gap between the frames inside a window.
        resize, mode, width, multiple: output geometry (``resize=(H, W)`` or ``"keep_aspect"``; ``mode``
            ``"resize" | "crop" | "pad"``).
        cover_end: end with a window on the last frame even when the stride does not land there.

    Returns:
        An iterator of window mappings (see the module docstring); the arguments and the sequence
        length are checked when it is created, not on the first iteration.
    """
    sequence = open_sequence(sequence)
    check_window_fits(sequence, window, step)
    reader = WindowReader(window, step, resize, mode, width=width, multiple=multiple)
    starts = window_starts(len(sequence), window, step, stride, cover_end)
    return (reader.read(sequence, start) for start in starts)
