"""Baselines by name, so that reports can loop over them: :data:`BASELINES`, :func:`run_baseline`."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from gpa_adapt.baselines.monocular_vo import opencv_vo
from gpa_adapt.baselines.trivial import constant_velocity
from gpa_adapt.errors import ConfigError, DataError

if TYPE_CHECKING:
    from gpa_adapt.data.sequence import FrameSequence

__all__ = [
    "BASELINES",
    "BaselineRun",
    "baseline_trajectory",
    "evaluate_baseline",
    "list_baselines",
    "run_baseline",
]


@dataclass(frozen=True)
class BaselineRun:
    """One baseline on one sequence: ``poses`` ``(N, 4, 4)`` float64 camera-to-world (unaligned, no
    scale), wall-clock ``seconds`` and baseline-specific ``info`` (the VO's failure and inlier counts)."""

    name: str
    poses: np.ndarray
    seconds: float
    info: dict[str, Any] = field(default_factory=dict)


def _constant_velocity(sequence: FrameSequence) -> BaselineRun:
    start = time.perf_counter()
    poses = constant_velocity(len(sequence))
    return BaselineRun("constant_velocity", poses, time.perf_counter() - start)


def _opencv_vo(sequence: FrameSequence) -> BaselineRun:
    result = opencv_vo(sequence)
    return BaselineRun("opencv_vo", result.poses, result.seconds, result.info())


BASELINES: dict[str, Callable[[FrameSequence], BaselineRun]] = {
    "constant_velocity": _constant_velocity,
    "opencv_vo": _opencv_vo,
}
"""Name -> function of a :class:`gpa_adapt.data.FrameSequence` returning a :class:`BaselineRun`."""


def list_baselines() -> list[str]:
    """Registered baseline names, in registration order."""
    return list(BASELINES)


def run_baseline(name: str, sequence: FrameSequence) -> BaselineRun:
    """Run baseline ``name`` on ``sequence`` (at least 2 frames); unknown names raise ConfigError."""
    if name not in BASELINES:
        raise ConfigError(f"unknown baseline {name!r}; expected one of {list_baselines()}")
    if len(sequence) < 2:
        label = getattr(sequence, "name", type(sequence).__name__)
        raise DataError(
            f"baseline {name!r} needs a sequence of at least 2 frames; {label} has {len(sequence)}"
        )
    return BASELINES[name](sequence)


def baseline_trajectory(name: str, sequence: FrameSequence) -> np.ndarray:
    """Camera-to-world poses ``(N, 4, 4)`` float64 of baseline ``name`` on ``sequence``."""
    return run_baseline(name, sequence).poses


def evaluate_baseline(
    name: str, sequence: Any, gt_path: str | os.PathLike, *, align: str = "sim3", fmt: str | None = None
) -> dict[str, Any]:
    """Metrics of baseline ``name`` run on ``sequence`` (object or spec) against a trajectory file.

    The same keys as :func:`gpa_adapt.metrics.evaluate_files` (``gpa-adapt eval --baseline``); the
    file must hold one pose per frame of the sequence.
    """
    from gpa_adapt.data import open_sequence
    from gpa_adapt.metrics import evaluate_trajectories
    from gpa_adapt.trajectory_io import load_trajectory

    gt = load_trajectory(gt_path, fmt).poses
    opened = open_sequence(sequence)
    if len(opened) != len(gt):
        raise DataError(
            f"{gt_path} has {len(gt)} poses but sequence {getattr(opened, 'name', sequence)!r} has "
            f"{len(opened)} frames; a baseline is scored frame by frame"
        )
    return evaluate_trajectories(gt, baseline_trajectory(name, opened), align=align)
