"""Chained sliding-window inference over a whole sequence, and the ``gpa-adapt predict`` output folder."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from gpa_adapt.errors import ConfigError, DataError
from gpa_adapt.files import atomic_write_text
from gpa_adapt.inference.adapters import as_window_predictor
from gpa_adapt.inference.chaining import CHAIN_ALIGNS, TrajectoryChainer
from gpa_adapt.inference.graph_prediction import predict_with_pose_graph
from gpa_adapt.inference.loops import LoopClosure
from gpa_adapt.inference.outputs import PlyWriter, Progress, write_array, write_depth, write_loops
from gpa_adapt.inference.prediction_folder import MANIFEST, PredictionFolder
from gpa_adapt.inference.types import ChainedFrame, TrajectoryPrediction, WindowPrediction
from gpa_adapt.trajectory_io import write_kitti, write_tum

__all__ = ["default_overlap", "predict_trajectory", "run_prediction"]

FrameSink = Callable[[ChainedFrame, torch.Tensor], None]


def default_overlap(window: int) -> int:
    """``max(1, window // 3)`` shared frames: 3 for the default window of 10."""
    return max(1, window // 3)


def _check_geometry(window: int, overlap: int | None) -> int:
    if not isinstance(window, int) or window < 2:
        raise ConfigError(f"window must be an integer >= 2 frames, got {window!r}")
    overlap = default_overlap(window) if overlap is None else overlap
    if not isinstance(overlap, int) or not 1 <= overlap < window:
        raise ConfigError(
            f"overlap must be an integer in [1, window - 1] = [1, {window - 1}], got {overlap!r}"
        )
    return overlap


def predict_trajectory(
    model: Any,
    sequence: Any,
    window: int = 10,
    overlap: int | None = None,
    align: str = "sim3",
    resize: Any = None,
    *,
    step: int = 1,
    mode: str = "resize",
    keep_depth: bool = False,
    on_frame: FrameSink | None = None,
    progress: bool = True,
    max_frames: int | None = None,
    known_intrinsics: bool = True,
    optimize: bool = False,
    loop_closure: bool | LoopClosure = False,
) -> TrajectoryPrediction:
    """Predict a whole sequence window by window and chain the windows into one trajectory.

    By default windows are chained as they come (streaming: a frame is final when emitted, memory stays
    flat). ``optimize=True`` puts them into a :class:`~gpa_adapt.inference.PoseGraph` instead, so a frame
    seen by several windows gets one fused pose; ``loop_closure`` (``True`` or a
    :class:`~gpa_adapt.inference.LoopClosure` with settings) also detects revisits from the backbone's own
    features, verifies each on a loop window and closes them in the graph (implies ``optimize``). Both
    emit frames to ``on_frame`` after the graph is solved (:mod:`gpa_adapt.inference.graph_prediction`).

    Args:
        model: an object with ``predict_window(images)``, a raw VGGT ``nn.Module`` or a callable
            ``images (S, 3, H, W) -> WindowPrediction`` (see :mod:`gpa_adapt.inference.adapters`).
        sequence: a sequence object or anything :func:`gpa_adapt.data.open_sequence` accepts.
        window: frames per window ``S``.
        overlap: frames shared by consecutive windows (>= 1; default ``max(1, window // 3)`` = 3 of 10:
            enough pixels for a stable Sim(3) at ~1.4x the cost of non-overlapping windows). The last
            window is shifted to end on the last frame, so it may share more.
        align: how the overlap fixes each window's scale and pose: ``"sim3"`` (default: a
            confidence-weighted Sim(3) of the shared frames' back-projected points fixes scale, rotation
            and translation from all shared pixels at once, which is what monocular windows of arbitrary
            scale need), ``"depth"`` (median depth ratio, pose from the first shared frame) or ``"none"``
            (rigid, for metric predictions only). See :mod:`gpa_adapt.inference.chaining`.
        resize, mode: network input geometry, passed to :func:`gpa_adapt.data.windows.windows`.
        step: gap between frames inside a window (windows then cover every ``step``-th frame).
        keep_depth: keep every frame's world-scale depth map in the result (memory grows with length;
            default off: depth goes to ``on_frame`` and is dropped).
        on_frame: called once per placed frame with ``(ChainedFrame, image (3, H, W))`` (streaming sink).
        progress: show a progress bar on stderr.
        max_frames: only use the first ``max_frames`` frames of the sequence.
        known_intrinsics: pass the sequence's (resized) K to ``predict_window`` when it takes an
            ``intrinsics`` argument (calibrated cameras); False lets the model predict K.
        optimize: solve a pose graph over all windows (overlap fusion) instead of streaming chaining.
        loop_closure: detect and close loops (see above); the result's ``loops`` lists the candidates.

    Returns:
        :class:`TrajectoryPrediction` with camera-to-world poses in the scale of the first window.
    """
    from gpa_adapt.data.sequence import open_sequence, truncate
    from gpa_adapt.data.windows import window_starts, windows

    overlap = _check_geometry(window, overlap)
    if align not in CHAIN_ALIGNS:
        raise ConfigError(f"align must be one of {CHAIN_ALIGNS}, got {align!r}")
    sequence = open_sequence(sequence)
    if max_frames is not None:
        sequence = truncate(sequence, max_frames)
    stride = (window - overlap) * step
    cover_end = step == 1
    total = len(window_starts(len(sequence), window, step, stride, cover_end))
    use_loops = loop_closure is not False and loop_closure is not None
    predictor = as_window_predictor(model, descriptors=use_loops)
    stream = windows(
        sequence, window=window, stride=stride, step=step, resize=resize, mode=mode, cover_end=cover_end
    )
    if optimize or use_loops:
        return predict_with_pose_graph(
            predictor,
            sequence,
            stream,
            total,
            align=align,
            resize=resize,
            mode=mode,
            loop_closure=loop_closure,
            keep_depth=keep_depth,
            on_frame=on_frame,
            progress=progress,
            known_intrinsics=known_intrinsics,
        )
    chainer = TrajectoryChainer(align)
    ids, poses, stamps, placed_by, depths = [], [], [], [], []
    bar = Progress(total, f"predict {getattr(sequence, 'name', '')}".strip(), progress)
    try:
        for win in stream:
            images = win["images"]
            pred = predictor(images, win["intrinsics"] if known_intrinsics else None)
            if not isinstance(pred, WindowPrediction):
                raise DataError(f"the model returned {type(pred).__name__}; expected a WindowPrediction")
            if pred.intrinsics is None:
                pred.intrinsics = win["intrinsics"]
            frame_ids = win["frame_ids"].tolist()
            position = {f: i for i, f in enumerate(frame_ids)}
            for frame in chainer.push(frame_ids, pred):
                i = position[frame.frame_id]
                ids.append(frame.frame_id)
                poses.append(frame.pose)
                stamps.append(float(win["timestamps"][i]))
                placed_by.append(frame.window)
                if keep_depth:
                    depths.append(frame.depth.float())
                if on_frame is not None:
                    on_frame(frame, images[i].detach().cpu())
            bar.update()
    finally:
        bar.close()
    order = torch.argsort(torch.tensor(ids, dtype=torch.int64), stable=True)
    frame_ids = torch.tensor(ids, dtype=torch.int64)[order]
    gt = sequence.gt_poses
    return TrajectoryPrediction(
        frame_ids=frame_ids,
        poses=torch.stack(poses)[order],
        timestamps=torch.tensor(stamps, dtype=torch.float64)[order],
        window=torch.tensor(placed_by, dtype=torch.int64)[order],
        scales=torch.tensor(chainer.scales, dtype=torch.float64),
        gt_poses=None if gt is None else torch.as_tensor(gt, dtype=torch.float64)[frame_ids],
        depths=[depths[i] for i in order.tolist()] if keep_depth else None,
    )


def run_prediction(
    model: Any,
    sequence: Any,
    out_dir: str | os.PathLike,
    *,
    window: int = 10,
    overlap: int | None = None,
    align: str = "sim3",
    resize: Any = None,
    save_depth: str | None = "png",
    save_conf: bool = False,
    save_ply: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    max_frames: int | None = None,
    ply_stride: int = 4,
    optimize: bool = False,
    loop_closure: bool | LoopClosure = False,
) -> Path:
    """Run :func:`predict_trajectory` and write its outputs into ``out_dir``; returns ``out_dir``.

    Files: ``poses.txt`` (KITTI, 12 numbers per frame), ``poses_tum.txt`` (TUM, the sequence's timestamps),
    ``frame_ids.txt`` (frame index per line of ``poses.txt``), ``depth/NNNNNN.png`` (16-bit, millimetres,
    0 = invalid) or ``.npy`` (float32 metres) when ``save_depth``, ``conf/NNNNNN.npy`` when ``save_conf``,
    ``points.ply`` (binary little-endian, every ``ply_stride``-th pixel, lowest-confidence quarter
    dropped) when ``save_ply``, and ``prediction.json`` (settings and per-window scales). Depth is in the
    chained trajectory's scale; ``prediction.json`` lists under ``files`` every file written. A
    non-empty ``out_dir`` is refused unless ``overwrite``, which replaces predict's own files only,
    and only once the new prediction is complete (:mod:`gpa_adapt.inference.prediction_folder`).

    ``optimize`` / ``loop_closure`` as in :func:`predict_trajectory`; with either, ``trajectory.png``
    (top-down view, against GT when the sequence has it) is written too, and with loop closure
    ``loops.txt`` (one candidate per line: frames, similarity, accepted, residual, agreement, reason).
    """
    if save_depth not in ("png", "npy", None):
        raise ConfigError(f"save_depth must be 'png', 'npy' or None, got {save_depth!r}")
    overlap = _check_geometry(window, overlap)
    folder = PredictionFolder(out_dir, overwrite)
    with folder:
        result = _predict_into(
            folder,
            model,
            sequence,
            window,
            overlap,
            align,
            resize,
            save_depth=save_depth,
            save_conf=save_conf,
            save_ply=save_ply,
            progress=progress,
            max_frames=max_frames,
            ply_stride=ply_stride,
            optimize=optimize,
            loop_closure=loop_closure,
        )
        meta = {
            "frames": len(result),
            "window": window,
            "overlap": overlap,
            "align": align,
            "resize": resize if resize is None or isinstance(resize, str) else list(resize),
            "window_scales": result.scales.tolist(),
            "optimize": bool(optimize or result.loops is not None),
            "loop_closure": result.loops is not None,
            "loops_accepted": None if result.loops is None else sum(r.accepted for r in result.loops),
            "depth": save_depth,
            "depth_unit": {"png": "millimetres (uint16)", "npy": "metres (float32)", None: None}[save_depth],
        }
        if result.loops is not None:
            write_loops(folder.path("loops.txt"), result.loops)
        if meta["optimize"]:
            _plot_topdown(folder.path("trajectory.png"), result)
        meta["files"] = sorted([*folder.staged(), MANIFEST])
        atomic_write_text(folder.path(MANIFEST), json.dumps(meta, indent=2) + "\n")
        folder.commit()
    return Path(out_dir)


def _predict_into(
    folder: PredictionFolder,
    model: Any,
    sequence: Any,
    window: int,
    overlap: int,
    align: str,
    resize: Any,
    *,
    save_depth: str | None,
    save_conf: bool,
    save_ply: bool,
    progress: bool,
    max_frames: int | None,
    ply_stride: int,
    optimize: bool,
    loop_closure: bool | LoopClosure,
) -> TrajectoryPrediction:
    """The prediction with its per-frame files (depth, confidence, point cloud) and trajectories
    written into the staging folder of ``folder``."""
    ply = PlyWriter(folder.path("points.ply"), pixel_stride=ply_stride) if save_ply else None

    def sink(frame: ChainedFrame, image: torch.Tensor) -> None:
        name = f"{frame.frame_id:06d}"
        if save_depth:
            write_depth(folder.path(f"depth/{name}"), frame.depth.float().numpy(), save_depth)
        if save_conf and frame.conf is not None:
            write_array(folder.path(f"conf/{name}.npy"), frame.conf.float().numpy())
        if ply is not None:
            ply.add(frame, image if image.shape[-2:] == frame.depth.shape[-2:] else None)

    try:
        result = predict_trajectory(
            model,
            sequence,
            window,
            overlap,
            align,
            resize,
            on_frame=sink,
            progress=progress,
            max_frames=max_frames,
            optimize=optimize,
            loop_closure=loop_closure,
        )
        if ply is not None:
            ply.close()
    finally:
        if ply is not None:
            ply.__exit__()
    write_kitti(folder.path("poses.txt"), result.poses)
    write_tum(folder.path("poses_tum.txt"), result.timestamps, result.poses)
    atomic_write_text(folder.path("frame_ids.txt"), "".join(f"{i}\n" for i in result.frame_ids.tolist()))
    return result


def _plot_topdown(path: Path, result: TrajectoryPrediction) -> None:
    """Top-down plot of the prediction (Sim(3)-aligned to GT when there is GT), accepted loops marked.

    The one call site of the plot with loops: ``loops=`` pairs of row indices into the trajectory.
    """
    from gpa_adapt.inference.plotting import plot_trajectories_topdown
    from gpa_adapt.metrics import align_trajectory

    est = result.poses
    gt = result.gt_poses
    if gt is not None:
        est, _ = align_trajectory(est, gt, mode="sim3")
    row = {f: n for n, f in enumerate(result.frame_ids.tolist())}
    pairs = [(row[r.i], row[r.j]) for r in (result.loops or []) if r.accepted]
    plot_trajectories_topdown(gt, est, path, window_ids=result.window.numpy(), loops=pairs, title=path.stem)
