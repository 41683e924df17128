"""Depth of a chained prediction against the sequence's ground truth, frame by frame as frames arrive.

Part of the one evaluation path (:mod:`gpa_adapt.adapt.evaluate`): every frame the chainer places is
compared with its ground truth at the resolution the network saw (ground truth resampled by nearest
neighbour with the window reader's geometry, :meth:`gpa_adapt.data.GeometryPlan.apply_depth`) by
:class:`gpa_adapt.metrics.DepthErrors` under the recipe's ``eval.depth_*`` protocol. A few frames are
kept for the report's depth strip (image, ground truth, scaled prediction, per-pixel error).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from gpa_adapt.data import plan_geometry, resize_depth_nearest
from gpa_adapt.inference import ChainedFrame, save_depth_comparison
from gpa_adapt.metrics import DEPTH_METRICS, DepthErrors, depth_valid_mask
from gpa_adapt.metrics.depth import depth_scale_ratios
from gpa_adapt.recipe import EvalSection

__all__ = ["STRIP_FRAMES", "SequenceDepth", "depth_metric", "depth_summary"]

STRIP_FRAMES = 3
"""Frames per sequence kept for the depth strip of the report."""


def depth_metric(section: EvalSection) -> DepthErrors:
    """A :class:`DepthErrors` with the recipe's protocol (``eval.depth_scaling``, ``_crop``, ``_max``)."""
    return DepthErrors(
        scaling=section.depth_scaling,
        crop=section.depth_crop,
        max_depth=float(section.depth_max),
        sync_on_compute=False,
    )


def depth_summary(metric: DepthErrors, section: EvalSection) -> dict[str, Any] | None:
    """``{abs_rel, ..., a3, frames, scaling}`` of a metric, or None when no frame had ground truth."""
    if int(metric.images) == 0:
        return None
    result = metric.compute()
    frames = int(result["images"])
    out: dict[str, Any] = {key: float(result[key]) for key in DEPTH_METRICS}
    out.update(frames=frames, scaling=section.depth_scaling)
    return out


class SequenceDepth:
    """Scores the frames of one sequence as the chainer emits them (an ``on_frame`` sink).

    ``reader(i)`` is the sequence's ground truth (:func:`gpa_adapt.data.depth_reader`); ``pooled``
    receives every frame too (all sequences of a reading together); ``strip_ids`` are the frames kept
    for :meth:`save_strip`. With ``scaling="sequence"`` frames are kept until :meth:`summary`, since
    one ratio needs them all.
    """

    def __init__(
        self,
        reader: Callable[[int], Tensor | None],
        section: EvalSection,
        pooled: DepthErrors,
        strip_ids: set[int],
    ) -> None:
        self.reader, self.section, self.pooled, self.strip_ids = reader, section, pooled, set(strip_ids)
        self.metric = depth_metric(section)
        self.strip: list[tuple[Tensor, Tensor, Tensor]] = []
        self._held: list[tuple[Tensor, Tensor]] = []

    def ground_truth_at(self, gt: Tensor, size: tuple[int, int]) -> Tensor:
        """``gt (H, W)`` at the network's ``size``: the window reader's geometry, nearest neighbour."""
        resize = tuple(self.section.resize) if self.section.resize else None
        plan = plan_geometry(tuple(gt.shape[-2:]), resize)
        out = plan.apply_depth(gt)
        return out if tuple(out.shape) == tuple(size) else resize_depth_nearest(gt, size)

    def __call__(self, frame: ChainedFrame, image: Tensor) -> None:
        gt = self.reader(frame.frame_id)
        if gt is None:
            return
        pred = frame.depth.detach().float().cpu()
        gt = self.ground_truth_at(torch.as_tensor(gt, dtype=torch.float32), tuple(pred.shape))
        if self.section.depth_scaling == "sequence":
            self._held.append((pred, gt))
        else:
            self.metric.update(pred, gt)
            self.pooled.update(pred, gt)
        if frame.frame_id in self.strip_ids:
            self.strip.append((image.detach().float().cpu(), gt, pred))

    def summary(self) -> dict[str, Any] | None:
        """The sequence's depth metrics (None when none of its frames had ground truth)."""
        if self._held:
            preds, gts = (torch.stack(items) for items in zip(*self._held))
            self.metric.update(preds, gts)
            self.pooled.update(preds, gts)
            self._held = []
        return depth_summary(self.metric, self.section)

    def save_strip(self, path: Path, label: str) -> Path | None:
        """Image | ground truth | scaled prediction | error of the kept frames, one row each."""
        if not self.strip:
            return None
        section = self.section
        rows = []
        for image, gt, pred in self.strip:
            valid = depth_valid_mask(gt, max_depth=float(section.depth_max), crop=section.depth_crop)
            ratio = depth_scale_ratios(pred.reshape(1, -1), gt.reshape(1, -1), valid.reshape(1, -1))
            scale = 1.0 if section.depth_scaling == "none" or not bool(valid.any()) else float(ratio[0])
            scaled = (pred.double() * scale).clamp(1e-3, float(section.depth_max)).float()
            rows.append((image, gt, scaled, valid))
        return save_depth_comparison(rows, path, label=label)
