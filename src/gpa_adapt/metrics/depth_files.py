"""Score a folder of predicted depth maps against ground truth (what ``gpa-adapt eval --depth`` prints).

Predictions are what ``gpa-adapt predict`` writes: ``depth/NNNNNN.png`` (16-bit, millimetres, 0 =
invalid) or ``NNNNNN.npy`` (float32 metres), the number being the frame index. Ground truth comes from
a sequence (``--sequence``: rendered depth, or KITTI annotated depth beside the frames or named with
``depth=``) or from a folder of KITTI annotated depth PNGs (``--gt-depth``: metres = value / 256),
matched by the integer in the file name (``0000000005.png`` is frame 5). Each ground-truth map is
resampled by nearest neighbour to the prediction's size (the network's resolution for a plain resize,
``predict``'s geometry) and scored by :class:`~gpa_adapt.metrics.DepthErrors`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gpa_adapt.errors import DataError
from gpa_adapt.metrics.depth import DEPTH_METRICS
from gpa_adapt.metrics.depth_metric import DepthErrors

__all__ = ["evaluate_depth_files", "format_depth_table", "read_predicted_depth"]

PREDICTED_SUFFIXES = (".png", ".npy")


def _frame_index(path: Path) -> int:
    try:
        return int(path.stem)
    except ValueError:
        raise DataError(
            f"depth map {path}: the file name must be the frame index (e.g. 000012{path.suffix})"
        ) from None


def _indexed_files(folder: Path, suffixes: tuple[str, ...], what: str) -> dict[int, Path]:
    if not folder.is_dir():
        raise DataError(f"{what} folder {folder} does not exist or is not a folder")
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes]
    if not files:
        raise DataError(f"{what} folder {folder} holds no {' or '.join(suffixes)} depth maps")
    indexed: dict[int, Path] = {}
    for path in sorted(files):
        index = _frame_index(path)
        if index in indexed:
            raise DataError(
                f"{what} folder {folder}: {indexed[index].name} and {path.name} are both frame {index}"
            )
        indexed[index] = path
    return indexed


def read_predicted_depth(path: str | Path) -> np.ndarray:
    """Metric depth ``(H, W)`` float32 of a prediction: a 16-bit millimetre PNG or a float32 ``.npy``."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise DataError(f"cannot read depth map {path}: {err}") from None
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
            raise DataError(
                f"depth map {path} holds {depth.dtype} {depth.shape}; expected float (H, W) metres"
            )
        return depth.astype(np.float32)
    from gpa_adapt.inference.outputs import read_depth_png

    return read_depth_png(path)


def evaluate_depth_files(
    pred: str | os.PathLike[str],
    *,
    sequence: Any = None,
    gt: str | os.PathLike[str] | None = None,
    scaling: str = "median",
    crop: str | None = None,
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
) -> dict[str, Any]:
    """Depth metrics of the predicted maps in ``pred`` against ``sequence``'s or ``gt``'s ground truth.

    Returns ``depth.abs_rel``, ..., ``depth.a3``, ``depth.frames`` (frames scored), ``depth.scaling``,
    ``depth.crop`` and ``depth.predicted`` (maps found). With ``scaling="sequence"`` all scored frames
    share one ratio. Exactly one of ``sequence`` and ``gt`` must be given.
    """
    from gpa_adapt.data import depth_reader, open_sequence, read_kitti_depth_png, resize_depth_nearest

    if (sequence is None) == (gt is None):
        raise DataError(
            "depth evaluation needs exactly one ground truth: a sequence or a folder of depth maps"
        )
    metric = DepthErrors(scaling=scaling, crop=crop, min_depth=min_depth, max_depth=max_depth)
    predicted = _indexed_files(Path(pred), PREDICTED_SUFFIXES, "predicted depth")
    if sequence is not None:
        opened = open_sequence(sequence)
        reader = depth_reader(opened)
        if reader is None:
            raise DataError(f"sequence {opened.name!r} has no ground-truth depth (see depth= in the docs)")
        count = len(opened)

        def truth(index: int) -> torch.Tensor | None:
            return reader(index) if 0 <= index < count else None
    else:
        gt_files = _indexed_files(Path(gt), (".png",), "ground-truth depth")

        def truth(index: int) -> torch.Tensor | None:
            path = gt_files.get(index)
            return None if path is None else torch.from_numpy(read_kitti_depth_png(path))

    preds, gts = [], []
    for index, path in sorted(predicted.items()):
        reference = truth(index)
        if reference is None:
            continue
        estimate = torch.from_numpy(read_predicted_depth(path))
        preds.append(estimate)
        gts.append(
            resize_depth_nearest(torch.as_tensor(reference, dtype=torch.float32), tuple(estimate.shape))
        )
    if not preds:
        raise DataError(f"no predicted depth map in {pred} has a ground-truth map of the same frame index")
    if scaling == "sequence":
        if len({tuple(p.shape) for p in preds}) > 1:
            raise DataError(f"predicted depth maps in {pred} differ in size; sequence scaling needs one size")
        metric.update(torch.stack(preds), torch.stack(gts))
    else:
        for estimate, reference in zip(preds, gts):
            metric.update(estimate, reference)
    values = metric.compute()
    results: dict[str, Any] = {f"depth.{key}": float(values[key]) for key in DEPTH_METRICS}
    results.update({
        "depth.frames": int(values["images"]),
        "depth.scaling": scaling,
        "depth.crop": crop,
        "depth.predicted": len(predicted),
    })  # fmt: skip
    return results


def format_depth_table(results: dict[str, Any]) -> str:
    """A small text table of :func:`evaluate_depth_files` results."""
    header = (
        f"depth maps: {results['depth.frames']} scored of {results['depth.predicted']}   scaling:"
        f" {results['depth.scaling']}   crop: {results['depth.crop'] or 'none'}"
    )
    names = ("AbsRel", "SqRel", "RMSE (m)", "RMSElog", "a1", "a2", "a3")
    row = "".join(f"{results[f'depth.{key}']:>12.6f}" for key in DEPTH_METRICS)
    return "\n".join([header, "".join(f"{name:>12}" for name in names), row])
