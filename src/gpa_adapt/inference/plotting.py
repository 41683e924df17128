"""Small OpenCV drawings for monitoring and reports: a top-down trajectory plot, a strip of depth maps
and a depth comparison against ground truth with its per-pixel error."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from gpa_adapt.errors import DataError
from gpa_adapt.files import write_image

__all__ = [
    "ERROR_MAP_MAX",
    "colorize_depth",
    "colorize_error",
    "plot_trajectories_topdown",
    "save_depth_comparison",
    "save_depth_strip",
]

GT_COLOR = (60, 170, 60)  # BGR green
EST_COLOR = (40, 40, 220)  # BGR red
OTHER_COLORS = ((220, 120, 30), (30, 160, 230), (130, 130, 130), (170, 170, 20), (30, 90, 150))
"""BGR blue, orange, grey, teal, brown: extra trajectories (baselines), in the order given."""
LOOP_COLOR = (200, 40, 200)  # BGR magenta
BOUNDARY_COLOR = (0, 0, 0)
ERROR_MAP_MAX = 0.5
"""Absolute relative error drawn at full colour in depth error maps (larger errors saturate)."""


def _positions(traj, what: str) -> np.ndarray:
    if isinstance(traj, torch.Tensor):
        traj = traj.detach().cpu().double().numpy()
    arr = np.asarray(traj, dtype=np.float64)
    if arr.ndim == 3 and arr.shape[1:] in ((4, 4), (3, 4)):
        arr = arr[:, :3, 3]
    if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0:
        raise DataError(f"{what} must be poses (N, 4, 4) or positions (N, 3), got shape {arr.shape}")
    return arr


def _write_png(path: Path, image: np.ndarray) -> Path:
    return write_image(path, image)


def _loop_pairs(loops, count: int) -> np.ndarray:
    """``loops`` as an ``(L, 2)`` int array of frame indices into a trajectory of ``count`` poses."""
    try:
        items = [tuple(pair) for pair in loops]
    except TypeError as err:
        raise DataError(f"loops must be a sequence of (i, j) frame-index pairs: {err}") from None
    if not items:
        return np.zeros((0, 2), np.int64)
    if any(len(pair) != 2 for pair in items):
        raise DataError(f"loops must be (i, j) frame-index pairs, got {items[:3]}")
    pairs = np.asarray(items, dtype=np.int64)
    bad = (pairs < 0) | (pairs >= count)
    if bad.any():
        row = int(np.nonzero(bad.any(1))[0][0])
        raise DataError(
            f"loop pair {tuple(int(v) for v in pairs[row])} is out of range: frame indices of the estimate"
            f" must lie in [0, {count})"
        )
    return pairs


def _window_starts(window_ids, count: int) -> np.ndarray | None:
    """Indices of the poses where the placing window changes (the first pose of each later window)."""
    if window_ids is None:
        return None
    ids = np.asarray(window_ids).reshape(-1)
    if len(ids) != count:
        raise DataError(f"window_ids has {len(ids)} entries for an estimate of {count} poses")
    return np.nonzero(ids[1:] != ids[:-1])[0] + 1


def plot_trajectories_topdown(
    gt,
    est,
    path: str | os.PathLike,
    *,
    window_ids: Sequence[int] | np.ndarray | None = None,
    others: Mapping[str, Any] | None = None,
    loops: Sequence[tuple[int, int]] | np.ndarray | None = None,
    size: int = 640,
    title: str | None = None,
) -> Path:
    """Draw GT (green), the estimate (red) and labelled extras from above into a PNG.

    The estimate is one connected line, however many windows it was chained from; with ``window_ids``
    (the window that placed each pose) a black cross marks the first pose of every window after the
    first, and the legend says so, so that windows are not mistaken for fragments. Every curve's first
    pose is circled. ``gt`` / ``est`` and every value of ``others`` (e.g. ``{"opencv_vo": poses}``,
    each drawn in its own colour with its name in the legend): poses ``(N, 4, 4)`` or positions
    ``(N, 3)``, drawn as given (align them to GT first; ``gt`` may be None). ``loops``: frame-index
    pairs ``(i, j)`` of the estimate, drawn as magenta segments between its positions ``i`` and ``j``.
    The view is the camera x-z plane (OpenCV axes: y points down), forward up, equal aspect, with a
    scale bar.
    """
    main = [] if gt is None else [("GT", _positions(gt, "gt"), GT_COLOR)]
    est_xyz = _positions(est, "est")
    starts = _window_starts(window_ids, len(est_xyz))
    main.append(("estimate (one chained line)" if starts is not None else "estimate", est_xyz, EST_COLOR))
    extras = [
        (str(name), _positions(traj, f"others[{name!r}]"), OTHER_COLORS[k % len(OTHER_COLORS)])
        for k, (name, traj) in enumerate((others or {}).items())
    ]
    curves = main + extras
    pairs = _loop_pairs(loops if loops is not None else [], len(est_xyz))
    xz = np.concatenate([c[:, [0, 2]] for _, c, _ in curves])
    lo, hi = xz.min(0), xz.max(0)
    span = max(float((hi - lo).max()), 1e-6)
    margin = 40
    scale = (size - 2 * margin) / span
    centre = (lo + hi) / 2

    def to_pixels(xyz: np.ndarray) -> np.ndarray:
        u = (xyz[:, 0] - centre[0]) * scale + size / 2
        v = size / 2 - (xyz[:, 2] - centre[1]) * scale
        return np.round(np.stack([u, v], 1)).astype(np.int32)

    canvas = np.full((size, size, 3), 255, np.uint8)
    for _, xyz, color in extras + main:  # GT and the estimate on top
        pts = to_pixels(xyz)
        cv2.polylines(canvas, [pts.reshape(-1, 1, 2)], False, color, 2, cv2.LINE_AA)
        cv2.circle(canvas, tuple(int(c) for c in pts[0]), 5, (0, 0, 0), 1, cv2.LINE_AA)
    est_px = to_pixels(est_xyz)
    for index in starts if starts is not None else []:
        centre_px = tuple(int(c) for c in est_px[index])
        cv2.drawMarker(canvas, centre_px, BOUNDARY_COLOR, cv2.MARKER_TILTED_CROSS, 9, 2, cv2.LINE_AA)
    for i, j in pairs:
        a, b = tuple(int(c) for c in est_px[i]), tuple(int(c) for c in est_px[j])
        cv2.line(canvas, a, b, LOOP_COLOR, 1, cv2.LINE_AA)
        cv2.circle(canvas, a, 3, LOOP_COLOR, -1, cv2.LINE_AA)
        cv2.circle(canvas, b, 3, LOOP_COLOR, -1, cv2.LINE_AA)
    font = cv2.FONT_HERSHEY_SIMPLEX
    legend = [(name, color, None) for name, _, color in curves]
    if starts is not None:
        legend.append((f"x  window start ({len(starts) + 1} windows)", BOUNDARY_COLOR, None))
    legend.append(("o  first pose", (0, 0, 0), None))
    if len(pairs):
        legend.append((f"loops ({len(pairs)})", LOOP_COLOR, None))
    for row, (name, color, _) in enumerate(legend):
        cv2.putText(canvas, name, (10, 20 + 18 * row), font, 0.5, color, 1, cv2.LINE_AA)
    if title:
        cv2.putText(canvas, title, (10, size - 12), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    bar_m = float(10 ** np.floor(np.log10(span / 4)))
    bar_px = round(bar_m * scale)
    cv2.line(canvas, (size - margin - bar_px, size - 18), (size - margin, size - 18), (0, 0, 0), 2)
    cv2.putText(
        canvas, f"{bar_m:g} m", (size - margin - bar_px, size - 24), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA
    )
    return _write_png(Path(path), canvas)


def colorize_depth(depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """``(H, W)`` depth -> ``(H, W, 3)`` uint8 BGR, coloured by inverse depth; invalid (<= 0) is black."""
    depth = np.asarray(depth, dtype=np.float64)
    valid = (depth > 0) & np.isfinite(depth)
    disp = np.where(valid, 1.0 / np.where(valid, depth, 1.0), 0.0)
    if lo is None or hi is None:
        vals = disp[valid]
        lo, hi = (np.percentile(vals, 2), np.percentile(vals, 98)) if vals.size else (0.0, 1.0)
    norm = np.clip((disp - lo) / max(hi - lo, 1e-12), 0, 1)
    colored = cv2.applyColorMap(np.round(norm * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)
    colored[~valid] = 0
    return colored


def save_depth_strip(depths, path: str | os.PathLike, *, images=None, max_frames: int = 8) -> Path:
    """Save up to ``max_frames`` depth maps side by side (shared colour scale) as one PNG.

    ``depths``: ``(S, H, W)`` array/tensor or a list of ``(H, W)`` maps of one size; ``images``
    (optional, ``(S, 3, H, W)`` RGB in [0, 1]) are drawn as a row above.
    """
    maps = [d.detach().cpu().numpy() if isinstance(d, torch.Tensor) else np.asarray(d) for d in depths]
    if not maps:
        raise DataError("save_depth_strip needs at least one depth map")
    if len(maps) > max_frames:
        maps = [maps[i] for i in np.linspace(0, len(maps) - 1, max_frames).round().astype(int)]
    shape = maps[0].shape
    if any(m.shape != shape or m.ndim != 2 for m in maps):
        raise DataError(f"depth maps must all be (H, W) of one size, got {[m.shape for m in maps]}")
    valid = np.concatenate([1.0 / m[(m > 0) & np.isfinite(m)] for m in maps])
    lo, hi = (np.percentile(valid, 2), np.percentile(valid, 98)) if valid.size else (0.0, 1.0)
    strip = np.concatenate([colorize_depth(m, lo, hi) for m in maps], axis=1)
    if images is not None:
        imgs = images.detach().cpu().numpy() if isinstance(images, torch.Tensor) else np.asarray(images)
        if len(imgs) > len(maps):
            imgs = imgs[np.linspace(0, len(imgs) - 1, len(maps)).round().astype(int)]
        rgb = np.concatenate([np.transpose(im, (1, 2, 0)) for im in imgs[: len(maps)]], axis=1)
        bgr = np.ascontiguousarray((np.clip(rgb, 0, 1) * 255).round().astype(np.uint8)[..., ::-1])
        if bgr.shape == strip.shape:
            strip = np.concatenate([bgr, strip], axis=0)
    return _write_png(Path(path), strip)


def _as_array(value: Any) -> np.ndarray:
    return np.asarray(value.detach().cpu() if isinstance(value, torch.Tensor) else value)


def colorize_error(error: np.ndarray, valid: np.ndarray, top: float = ERROR_MAP_MAX) -> np.ndarray:
    """``(H, W)`` absolute relative error -> BGR (0 dark blue .. ``top`` and above yellow); no GT black."""
    norm = np.clip(np.nan_to_num(np.asarray(error, np.float64)) / top, 0, 1)
    colored = cv2.applyColorMap(np.round(norm * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    colored[~np.asarray(valid, bool)] = 0
    return colored


def save_depth_comparison(rows, path: str | os.PathLike, *, label: str | None = None) -> Path:
    """One PNG with a row per frame: image | ground truth | prediction | per-pixel error.

    ``rows``: ``(image (3, H, W) in [0, 1], gt (H, W), pred (H, W), valid (H, W) bool)`` with the
    prediction already scaled as the metrics scale it; depth is coloured by inverse depth on the
    ground truth's scale, the error is ``|pred - gt| / gt`` where ``valid`` (see :func:`colorize_error`).
    """
    rows = [
        tuple(np.asarray(x.detach().cpu() if isinstance(x, torch.Tensor) else x) for x in r) for r in rows
    ]
    if not rows:
        raise DataError("save_depth_comparison needs at least one frame")
    gts = np.concatenate([gt[valid] for _, gt, _, valid in rows])
    disp = 1.0 / gts[gts > 0] if gts.size else np.ones(1)
    lo, hi = np.percentile(disp, 2), np.percentile(disp, 98)
    out = []
    for image, gt, pred, valid in rows:
        rgb = np.transpose(np.clip(image, 0, 1), (1, 2, 0))
        bgr = np.ascontiguousarray((rgb * 255).round().astype(np.uint8)[..., ::-1])
        error = np.where(valid, np.abs(pred - gt) / np.where(valid, gt, 1.0), 0.0)
        shown_gt = np.where(valid, gt, 0.0)
        tiles = [
            bgr,
            colorize_depth(shown_gt, lo, hi),
            colorize_depth(pred, lo, hi),
            colorize_error(error, valid),
        ]
        out.append(np.concatenate(tiles, axis=1))
    canvas = np.concatenate(out, axis=0)
    if label:
        cv2.putText(canvas, label, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
    return _write_png(Path(path), canvas)
