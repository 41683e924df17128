"""Lightning callback: chained inference on validation sequences during training, metrics and plots.

Prediction and scoring are those of :mod:`gpa_adapt.adapt.evaluate` (the one evaluation path), so the
callback, ``fit`` and ``validate`` report identical numbers for the same network and sequence.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch

from gpa_adapt.adapt.depth_scores import SequenceDepth, depth_metric
from gpa_adapt.adapt.evaluate import ScoredTrajectory, plot_scored, predict_sequence, score_trajectory
from gpa_adapt.data import depth_reader
from gpa_adapt.inference import ChainedFrame, default_overlap, plot_trajectories_topdown, save_depth_strip
from gpa_adapt.recipe import EvalSection

__all__ = ["TrajectoryEvalCallback"]

_LOGGED = ("ate_rmse", "rpe_trans_rmse", "rpe_rot_rmse")


class TrajectoryEvalCallback(pl.Callback):
    """Every ``every_n_steps`` training steps and at the end of validation, predict each validation
    sequence with chained inference (``pl_module.predict_window``), log ATE / RPE and save plots.

    Logged (rank 0, via ``pl_module.log``): ``{prefix}/{name}/ate_rmse``, ``.../rpe_trans_rmse``,
    ``.../rpe_rot_rmse`` (after ``eval_align`` alignment) for sequences with ground truth, and
    ``.../depth_abs_rel``, ``.../depth_a1`` for sequences with ground-truth depth (median scaling).
    Saved under ``{run folder}/{subdir}/``: ``{name}_step{N:07d}_traj.png`` (top-down, aligned estimate
    vs GT, one chained line with the window starts marked) and ``{name}_step{N:07d}_depth.png`` (a
    strip of depth maps). The run folder is ``trainer.log_dir`` or ``trainer.default_root_dir``.

    Args:
        sequences: sequence objects / specs (named by their ``name``), or a mapping name -> sequence.
        every_n_steps: evaluation period in optimizer steps (0 or None: only at validation end).
        window, overlap, align, resize: chained-inference settings (see
            :func:`gpa_adapt.inference.predict_trajectory`).
        eval_align: trajectory alignment before the metrics (``"sim3"`` for monocular).
        max_frames: only the first ``max_frames`` frames of each sequence (keeps the check cheap).
        on_validation_end: also evaluate at the end of every validation epoch (not during sanity checks).
        depth_frames: depth maps in the strip.
    """

    def __init__(
        self,
        sequences: Sequence[Any] | Mapping[str, Any],
        every_n_steps: int | None = 1000,
        *,
        window: int = 10,
        overlap: int | None = None,
        align: str = "sim3",
        resize: Any = None,
        eval_align: str = "sim3",
        max_frames: int | None = None,
        on_validation_end: bool = True,
        save_plots: bool = True,
        depth_frames: int = 6,
        prefix: str = "traj",
        subdir: str = "trajectory_eval",
    ) -> None:
        super().__init__()
        self._specs = dict(sequences) if isinstance(sequences, Mapping) else list(sequences)
        self.every_n_steps = every_n_steps or 0
        self.window, self.overlap, self.align, self.resize = window, overlap, align, resize
        self.eval_align, self.max_frames = eval_align, max_frames
        self.on_validation_end_enabled, self.save_plots = on_validation_end, save_plots
        self.depth_frames, self.prefix, self.subdir = depth_frames, prefix, subdir
        self._sequences: list[tuple[str, Any]] | None = None
        self._last_step = -1
        self.last_results: dict[str, dict[str, Any]] = {}

    def _open(self) -> list[tuple[str, Any]]:
        if self._sequences is None:
            from gpa_adapt.data.sequence import open_sequence

            items = self._specs.items() if isinstance(self._specs, dict) else [(None, s) for s in self._specs]
            opened = []
            for i, (name, spec) in enumerate(items):
                seq = open_sequence(spec)
                opened.append((name or getattr(seq, "name", None) or f"seq{i}", seq))
            self._sequences = opened
        return self._sequences

    @staticmethod
    def run_dir(trainer: pl.Trainer) -> Path:
        return Path(trainer.log_dir or trainer.default_root_dir)

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, *args: Any) -> None:
        step = trainer.global_step
        if self.every_n_steps and step > 0 and step % self.every_n_steps == 0 and step != self._last_step:
            self.evaluate(trainer, pl_module)

    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self.on_validation_end_enabled and not trainer.sanity_checking:
            self.evaluate(trainer, pl_module)

    def evaluate(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> dict[str, dict[str, Any]]:
        """Run the check now; returns ``{name: metrics}`` (also kept in ``last_results``)."""
        step = trainer.global_step
        self._last_step = step
        if not trainer.is_global_zero:
            return {}
        results = {}
        was_training = pl_module.training
        pl_module.eval()
        try:
            for name, sequence in self._open():
                results[name] = self._evaluate_one(trainer, pl_module, name, sequence, step)
        finally:
            pl_module.train(was_training)
        self.last_results = results
        return results

    def _evaluate_one(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, name: str, sequence: Any, step: int
    ) -> dict[str, Any]:
        strip: list[tuple[torch.Tensor, torch.Tensor]] = []
        n = len(sequence) if self.max_frames is None else min(self.max_frames, len(sequence))
        wanted = set(torch.linspace(0, n - 1, max(1, self.depth_frames)).round().long().tolist())

        section = EvalSection(
            window=self.window,
            overlap=self.overlap if self.overlap is not None else default_overlap(self.window),
            align=self.eval_align,
            resize=list(self.resize) if isinstance(self.resize, list | tuple) else None,
        )
        reader = depth_reader(sequence)
        depth = SequenceDepth(reader, section, depth_metric(section), set()) if reader is not None else None

        def sink(frame: ChainedFrame, image: torch.Tensor) -> None:
            if self.save_plots and frame.frame_id in wanted:
                strip.append((frame.depth.float(), image))
            if depth is not None:
                depth(frame, image)

        traj = predict_sequence(
            pl_module,
            sequence,
            section,
            on_frame=sink if self.save_plots or depth is not None else None,
            max_frames=self.max_frames,
            chain_align=self.align,
        )
        metrics: dict[str, Any] = {"num_poses": len(traj)}
        depth_result = depth.summary() if depth is not None else None
        if depth_result is not None:
            metrics["depth"] = depth_result
            for key in ("abs_rel", "a1"):
                pl_module.log(f"{self.prefix}/{name}/depth_{key}", depth_result[key], rank_zero_only=True)
        scored = None
        if traj.gt_poses is not None:
            scored = ScoredTrajectory(
                name, traj.poses, traj.gt_poses, score_trajectory(traj.poses, traj.gt_poses, self.eval_align),
                traj.window,
            )  # fmt: skip
            metrics.update(scored.metrics)
            for key in _LOGGED:
                pl_module.log(f"{self.prefix}/{name}/{key}", float(metrics[key]), rank_zero_only=True)
        if self.save_plots:
            out = self.run_dir(trainer) / self.subdir
            stem = f"{_safe(name)}_step{step:07d}"
            if scored is not None:
                plot_scored(scored, out / f"{stem}_traj.png", self.eval_align)
            else:
                plot_trajectories_topdown(None, traj.poses, out / f"{stem}_traj.png", window_ids=traj.window)
            if strip:
                depths, images = zip(*strip)
                save_depth_strip(list(depths), out / f"{stem}_depth.png", images=torch.stack(images))
        return metrics


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in str(name)).strip("._") or "sequence"
