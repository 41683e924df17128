"""The one evaluation path: chained prediction of whole sequences, scored by the torchmetrics classes.

``fit`` (before / after adaptation), ``validate`` and :class:`~gpa_adapt.callbacks.TrajectoryEvalCallback`
all call :func:`evaluate_model`; the trajectories of the baselines a reviewer asks for (a
constant-velocity straight line, a classical OpenCV VO) go through :func:`score_trajectories`,
the same scoring. Every metric comes from :class:`~gpa_adapt.metrics.AbsoluteTrajectoryError` and
:class:`~gpa_adapt.metrics.RelativePoseError` (Sim(3)-aligned per sequence by default): per sequence,
and pooled over all frames of all sequences for the summary (the classes' ``cat`` states, so a
multi-process run reduces to the same numbers). Sequences with ground-truth depth are scored for depth
as well (:mod:`gpa_adapt.adapt.depth_scores`): ``depth`` per sequence and pooled over all frames.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from gpa_adapt.adapt.depth_scores import STRIP_FRAMES, SequenceDepth, depth_metric, depth_summary
from gpa_adapt.data import FrameSequence, depth_reader, open_sequence
from gpa_adapt.errors import DataError
from gpa_adapt.inference import TrajectoryPrediction, plot_trajectories_topdown, predict_trajectory
from gpa_adapt.metrics import AbsoluteTrajectoryError, RelativePoseError, align_trajectory
from gpa_adapt.recipe import EvalSection

__all__ = [
    "METRIC_KEYS",
    "ScoredTrajectory",
    "evaluate_baselines",
    "evaluate_model",
    "predict_sequence",
    "score_trajectories",
    "score_trajectory",
]

METRIC_KEYS = ("ate_rmse", "ate_mean", "rpe_trans_rmse", "rpe_trans_mean", "rpe_rot_rmse")
"""What every report holds per sequence and pooled: ATE (m), RPE translation (m), RPE rotation (deg)."""


class _Scores:
    """ATE and RPE metric objects for one group of sequences."""

    def __init__(self, align: str) -> None:
        self.ate = AbsoluteTrajectoryError(align=align, sync_on_compute=False)
        self.rpe = RelativePoseError(align=align, sync_on_compute=False)

    def update(self, est: Tensor, gt: Tensor) -> None:
        self.ate.update(est, gt)
        self.rpe.update(est, gt)

    def compute(self) -> dict[str, float]:
        ate, rpe = self.ate.compute(), self.rpe.compute()
        return {
            "ate_rmse": float(ate["rmse"]),
            "ate_mean": float(ate["mean"]),
            "rpe_trans_rmse": float(rpe["trans_rmse"]),
            "rpe_trans_mean": float(rpe["trans_mean"]),
            "rpe_rot_rmse": float(rpe["rot_rmse"]),
        }


def score_trajectory(est: Tensor, gt: Tensor, align: str = "sim3") -> dict[str, float]:
    """:data:`METRIC_KEYS` of one associated trajectory pair ``(N, 4, 4)`` after ``align``."""
    scores = _Scores(align)
    scores.update(torch.as_tensor(est, dtype=torch.float64), torch.as_tensor(gt, dtype=torch.float64))
    return scores.compute()


@dataclass
class ScoredTrajectory:
    """A sequence's estimate with its ground truth and metrics (``poses``/``gt`` ``(N, 4, 4)`` float64)."""

    name: str
    poses: Tensor
    gt: Tensor
    metrics: dict[str, Any]
    window: Tensor | None = None


def predict_sequence(
    model: Any,
    sequence: FrameSequence,
    section: EvalSection,
    *,
    on_frame: Callable[..., None] | None = None,
    max_frames: int | None = None,
    chain_align: str = "sim3",
) -> TrajectoryPrediction:
    """Chained prediction of ``sequence`` with the evaluation settings (window, overlap, resize)."""
    trajectory = predict_trajectory(
        model,
        sequence,
        window=section.window,
        overlap=section.overlap,
        align=chain_align,
        resize=tuple(section.resize) if section.resize else None,
        on_frame=on_frame,
        progress=False,
        max_frames=max_frames,
    )
    if not bool(torch.isfinite(trajectory.poses).all()):
        raise DataError(
            f"the predicted trajectory of {getattr(sequence, 'name', '?')!r} has non-finite poses"
        )
    return trajectory


def _ground_truth(sequence: FrameSequence) -> Tensor:
    if sequence.gt_poses is None:
        raise DataError(f"evaluation sequence {getattr(sequence, 'name', '?')!r} has no ground-truth poses")
    return torch.as_tensor(sequence.gt_poses, dtype=torch.float64)


def _summary(scored: Sequence[ScoredTrajectory], align: str) -> dict[str, Any]:
    """Per-sequence metrics and the pooled ones (all frames of all sequences)."""
    pooled = _Scores(align)
    for item in scored:
        pooled.update(item.poses, item.gt)
    per_sequence = {item.name: {**item.metrics, "num_poses": len(item.poses)} for item in scored}
    return {"sequences": per_sequence, **(pooled.compute() if scored else dict.fromkeys(METRIC_KEYS))}


def score_trajectories(
    trajectories: Mapping[str, tuple[Tensor, Tensor]], align: str = "sim3"
) -> tuple[dict[str, Any], list[ScoredTrajectory]]:
    """Score given ``{name: (estimate, gt)}`` trajectories; returns the summary and the scored items."""
    scored = [
        ScoredTrajectory(name, est.double(), gt.double(), score_trajectory(est, gt, align))
        for name, (est, gt) in trajectories.items()
    ]
    return _summary(scored, align), scored


def evaluate_model(
    model: Any,
    sequences: Sequence[Any],
    section: EvalSection,
    *,
    plot_dir: Path | None = None,
    tag: str = "eval",
    others: Mapping[str, Mapping[str, Tensor]] | None = None,
) -> dict[str, Any]:
    """ATE / RPE (and depth, where there is ground truth) of ``model`` on each sequence, and pooled.

    Returns ``{"sequences": {name: {ate_rmse, ..., num_poses, depth?}}, "ate_rmse": pooled, ...,
    "depth"?: pooled}``; ``depth`` holds ``abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3, frames,
    scaling`` and is left out where no frame has ground-truth depth. With ``plot_dir`` (and
    ``section.plot``) a top-down plot per sequence goes to ``plot_dir/<tag>_<name>.png``, drawing also
    ``others[label][name]`` trajectories (e.g. baselines), each aligned to the ground truth like the
    estimate, and for sequences with depth a depth strip to ``plot_dir/<tag>_<name>_depth.png``.
    """
    scored = []
    pooled_depth = depth_metric(section)
    strips: list[tuple[str, SequenceDepth]] = []
    for spec in sequences:
        sequence = open_sequence(spec)
        gt = _ground_truth(sequence)
        reader = depth_reader(sequence)
        depth = None
        if reader is not None:
            wanted = torch.linspace(0, len(sequence) - 1, STRIP_FRAMES).round().long().tolist()
            depth = SequenceDepth(reader, section, pooled_depth, set(wanted))
        trajectory = predict_sequence(model, sequence, section, on_frame=depth)
        gt = gt[trajectory.frame_ids]
        metrics: dict[str, Any] = score_trajectory(trajectory.poses, gt, section.align)
        if depth is not None and (result := depth.summary()) is not None:
            metrics["depth"] = result
            strips.append((sequence.name, depth))
        scored.append(ScoredTrajectory(sequence.name, trajectory.poses, gt, metrics, trajectory.window))
    if plot_dir is not None and section.plot:
        for item in scored:
            extra = {label: runs[item.name] for label, runs in (others or {}).items() if item.name in runs}
            plot_scored(item, plot_dir / f"{tag}_{item.name}.png", section.align, extra)
        for name, depth in strips:
            depth.save_strip(plot_dir / f"{tag}_{name}_depth.png", tag)
    summary = _summary(scored, section.align)
    pooled = depth_summary(pooled_depth, section)
    if pooled is not None:
        summary["depth"] = pooled
    return summary


def plot_scored(
    item: ScoredTrajectory, path: Path, align: str, others: Mapping[str, Tensor] | None = None
) -> Path:
    """Top-down plot of a scored trajectory (aligned to its GT), with other aligned trajectories."""
    aligned, _ = align_trajectory(item.poses, item.gt, mode=align)
    title = f"{path.stem}  ATE {item.metrics['ate_rmse']:.3f} m"
    extra = {
        label: align_trajectory(poses.double(), item.gt, mode=align)[0]
        for label, poses in (others or {}).items()
    }
    return plot_trajectories_topdown(
        item.gt, aligned, path, window_ids=item.window, title=title, others=extra or None
    )


def evaluate_baselines(
    sequences: Sequence[Any], names: Sequence[str] | None = None, align: str = "sim3"
) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """Run the baselines ``names`` (default: all registered) on each sequence and score them.

    Returns ``(summaries, runs)``: ``summaries[name]`` has the layout of :func:`evaluate_model`'s
    result, ``runs[name][sequence_name]`` is the :class:`~gpa_adapt.baselines.BaselineRun` (poses,
    timing, diagnostics such as the VO's failed steps).
    """
    from gpa_adapt.baselines import list_baselines, run_baseline

    opened = [open_sequence(spec) for spec in sequences]
    summaries: dict[str, Any] = {}
    runs: dict[str, dict[str, Any]] = {}
    for name in list_baselines() if names is None else list(names):
        runs[name] = {seq.name: run_baseline(name, seq) for seq in opened}
        pairs = {
            seq.name: (torch.as_tensor(runs[name][seq.name].poses, dtype=torch.float64), _ground_truth(seq))
            for seq in opened
        }
        summaries[name], _ = score_trajectories(pairs, align)
    return summaries, runs
