"""Chain overlapping window predictions into one camera-to-world trajectory.

Window ``k`` (poses relative to its frame 0, arbitrary scale) is mapped into the chained world frame by
a similarity ``S_k = S_{k-1} ∘ A_k``, where ``A_k`` maps window ``k``'s coordinates into window
``k-1``'s using the frames both windows share (:func:`fit_overlap`):

- ``"none"``: rigid, from the first shared frame's two poses (scale 1: each window keeps its own scale,
  so scale drifts; only right for metric predictions),
- ``"depth"``: scale = median of ``depth_{k-1} / depth_k`` over the shared frames' confident pixels,
  rotation and translation from the first shared frame,
- ``"sim3"`` (default): confidence-weighted Umeyama Sim(3) between the shared frames' back-projected
  points in both windows (the same pixel of the same image is a correspondence; weights
  ``sqrt(c_{k-1} c_k)``, as VGGT-Long does with its point maps), started from the median depth ratio
  and refined by a few IRLS steps with Tukey weights (see :func:`robust_sim3`).
  It uses every shared pixel of every shared frame for scale, rotation and translation at once, so
  one bad pose of the anchor frame does not carry over; ``"depth"`` is the cheaper fallback.

Without depth, :func:`fit_overlap_poses` fits ``A_k`` to the shared frames' poses (at least two).
Both fits also say how well they fit (:class:`OverlapFit`), which the pose graph
(:class:`gpa_adapt.inference.PoseGraph`) turns into edge weights.

Shared frames keep the pose of the first window that placed them (streaming: a frame is final when
emitted). Only the previous window is held in memory, so memory stays flat with sequence length.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from gpa_adapt.errors import DataError
from gpa_adapt.geometry.camera import backproject
from gpa_adapt.geometry.se3 import orthonormalize_rotation, rotation_angle
from gpa_adapt.geometry.sim3 import Similarity, robust_sim3
from gpa_adapt.inference.types import ChainedFrame, WindowPrediction

__all__ = [
    "CHAIN_ALIGNS",
    "OverlapFit",
    "TrajectoryChainer",
    "WindowGeometry",
    "chain_windows",
    "fit_overlap",
    "fit_overlap_poses",
]

CHAIN_ALIGNS = ("sim3", "depth", "none")


class WindowGeometry:
    """What an overlap fit reads from one window: frame ids, window-frame poses, depth, confidence, K.

    Args:
        frame_ids: ``(S,)`` sequence frame indices.
        poses: ``(S, 4, 4)`` camera-to-window poses (any scale).
        depth: ``(S, H, W)`` z-depth in the poses' scale (0 = invalid), or None (pose-only fits).
        conf: ``(S, H, W)`` confidence (higher is better) or None.
        intrinsics: ``(3, 3)`` or ``(S, 3, 3)``; needed with ``depth``.
    """

    def __init__(
        self,
        frame_ids: Sequence[int] | Tensor,
        poses: Tensor,
        depth: Tensor | None = None,
        conf: Tensor | None = None,
        intrinsics: Tensor | None = None,
    ) -> None:
        ids = [int(f) for f in (frame_ids.tolist() if isinstance(frame_ids, Tensor) else frame_ids)]
        S = len(ids)
        self.frame_ids = ids
        self.index = {f: i for i, f in enumerate(ids)}
        self.poses = poses.detach().to("cpu", torch.float64)
        self.depth = None if depth is None else depth.detach().to("cpu", torch.float64)
        self.conf = None if conf is None else conf.detach().to("cpu", torch.float64)
        self.K = None
        if intrinsics is not None:
            K = intrinsics.detach().to("cpu", torch.float64)
            self.K = K.expand(S, 3, 3) if K.ndim == 2 else K
        elif depth is not None:
            raise DataError("a window with depth needs its intrinsics (3, 3) to back-project the depth")


@dataclass(frozen=True)
class OverlapFit:
    """The Sim(3) ``transform`` mapping window ``cur``'s coordinates into window ``prev``'s, and its quality.

    ``frames``: shared frames used; ``points``: correspondences (pixels for depth fits, frames for pose
    fits); ``rot_rms`` (radians: the shared frames' rotations) and ``rms`` (the RMS point residual of
    a Sim(3) depth fit, else the shared camera centres' RMS residual; in ``prev``'s units) measure how
    well the two windows agree after the fit; ``centre_rms``: the shared camera centres' RMS residual
    in ``prev``'s units, whatever the fit (NaN when not computed); ``scale_fitted``: False when the
    scale was not measured but set to 1 (``align="none"``, or too few valid pixels); ``scale_from``:
    ``"depth"`` (depth ratio or point fit), ``"poses"`` (camera centres) or ``"none"``.
    """

    transform: Similarity
    frames: int
    points: int
    rot_rms: float
    rms: float
    scale_fitted: bool = True
    centre_rms: float = math.nan
    scale_from: str = "depth"


def _valid_pixels(
    prev: WindowGeometry, cur: WindowGeometry, f: int, conf_quantile: float
) -> tuple[Tensor, Tensor]:
    """Flat indices of pixels usable for frame ``f`` and their weights."""
    d_prev, d_cur = prev.depth[prev.index[f]], cur.depth[cur.index[f]]
    if d_prev.shape != d_cur.shape:
        raise DataError(
            f"frame {f}: depth {tuple(d_prev.shape)} vs {tuple(d_cur.shape)} in consecutive windows"
        )
    valid = (d_prev > 0) & (d_cur > 0) & torch.isfinite(d_prev) & torch.isfinite(d_cur)
    weight = torch.ones_like(d_prev)
    if prev.conf is not None and cur.conf is not None:
        c_prev, c_cur = prev.conf[prev.index[f]], cur.conf[cur.index[f]]
        for c in (c_prev, c_cur):
            if valid.any():
                valid &= c >= torch.quantile(c[valid].float(), conf_quantile).to(c.dtype)
        weight = torch.sqrt(c_prev.clamp(min=0) * c_cur.clamp(min=0))
    flat = torch.nonzero(valid.reshape(-1))[:, 0]
    return flat, weight.reshape(-1)[flat]


def _from_anchor(P_prev: Tensor, P_cur: Tensor, scale: Tensor) -> Similarity:
    """Similarity with ``scale`` mapping the anchor frame's pose in ``cur`` onto its pose in ``prev``."""
    R = P_prev[:3, :3] @ P_cur[:3, :3].T
    t = P_prev[:3, 3] - scale * (R @ P_cur[:3, 3])
    return Similarity(scale.to(torch.float64), R, t)


def _depth_ratio(
    prev: WindowGeometry, cur: WindowGeometry, pixels: list[tuple[int, Tensor, Tensor]]
) -> Tensor:
    """Median of ``depth_prev / depth_cur`` over the usable pixels of the shared frames."""
    ratios = [
        prev.depth[prev.index[f]].reshape(-1)[idx] / cur.depth[cur.index[f]].reshape(-1)[idx]
        for f, idx, _ in pixels
    ]
    return torch.cat(ratios).median()


def _pose_agreement(
    prev: WindowGeometry, cur: WindowGeometry, shared: list[int], fit: Similarity
) -> tuple[float, float]:
    """RMS rotation disagreement (radians) of the shared frames after ``fit``, and RMS position residual."""
    Pp = prev.poses[[prev.index[f] for f in shared]]
    Pc = fit.apply_poses(cur.poses[[cur.index[f] for f in shared]])
    rot = rotation_angle(Pp[:, :3, :3].transpose(-1, -2) @ Pc[:, :3, :3])
    pos = (Pp[:, :3, 3] - Pc[:, :3, 3]).norm(dim=-1)
    return float(rot.square().mean().sqrt()), float(pos.square().mean().sqrt())


def fit_overlap(
    prev: WindowGeometry,
    cur: WindowGeometry,
    align: str = "sim3",
    *,
    conf_quantile: float = 0.25,
    max_points: int = 50_000,
    min_points: int = 50,
    irls_iters: int = 3,
    label: str = "window",
) -> OverlapFit:
    """Similarity mapping window ``cur``'s coordinates into window ``prev``'s from their shared frames' depth.

    ``align`` as in the module docstring; ``label`` names the window in warnings. Fewer than
    ``min_points`` usable shared pixels fall back to scale 1 on the first shared frame, with a
    :class:`RuntimeWarning`. Raises :class:`DataError` when the windows share no frame.
    """
    if align not in CHAIN_ALIGNS:
        raise DataError(f"chaining align must be one of {CHAIN_ALIGNS}, got {align!r}")
    shared = [f for f in cur.frame_ids if f in prev.index]
    if not shared:
        raise DataError(
            f"{label} (frames {cur.frame_ids[0]}..{cur.frame_ids[-1]}) shares no frame with the"
            " previous window; windows must overlap by at least one frame"
        )
    if prev.depth is None or cur.depth is None:
        raise DataError(f"{label}: a depth fit needs depth in both windows (use fit_overlap_poses without)")
    anchor = shared[0]
    P_prev, P_cur = prev.poses[prev.index[anchor]], cur.poses[cur.index[anchor]]
    one = torch.ones((), dtype=torch.float64)
    pixels = [] if align == "none" else [(f, *_valid_pixels(prev, cur, f, conf_quantile)) for f in shared]
    count = sum(len(idx) for _, idx, _ in pixels)
    if align == "none" or count < min_points:
        if align != "none":
            warnings.warn(
                f"{label}: only {count} valid shared pixels; chaining with scale 1",
                RuntimeWarning,
                stacklevel=3,
            )
        fit = _from_anchor(P_prev, P_cur, one)
        rot, centres = _pose_agreement(prev, cur, shared, fit)
        return OverlapFit(fit, len(shared), count, rot, centres, False, centres, "none")
    scale = _depth_ratio(prev, cur, pixels)
    if align == "depth":
        fit = _from_anchor(P_prev, P_cur, scale)
        rot, centres = _pose_agreement(prev, cur, shared, fit)
        return OverlapFit(fit, len(shared), count, rot, centres, centre_rms=centres)
    src, dst, weights = [], [], []
    stride = max(1, count // max_points)
    for f, idx, w in pixels:
        idx, w = idx[::stride], w[::stride]
        for window, out in ((cur, src), (prev, dst)):
            i = window.index[f]
            pts = backproject(window.depth[i], window.K[i]).reshape(-1, 3)[idx]
            out.append(pts @ window.poses[i, :3, :3].T + window.poses[i, :3, 3])
        weights.append(w)
    src, dst, w = torch.cat(src), torch.cat(dst), torch.cat(weights)
    fit = robust_sim3(src, dst, w, irls_iters, scale)
    residual = (dst - fit.apply_points(src)).norm(dim=-1)
    inlier = residual <= 4.685 * 1.4826 * residual.median()
    mse = (residual[inlier].square() * w[inlier]).sum() / w[inlier].sum().clamp_min(1e-300)
    rot, centres = _pose_agreement(prev, cur, shared, fit)
    return OverlapFit(fit, len(shared), len(src), rot, math.sqrt(float(mse)), centre_rms=centres)


def fit_overlap_poses(prev: WindowGeometry, cur: WindowGeometry, *, label: str = "window") -> OverlapFit:
    """Similarity mapping window ``cur``'s coordinates into window ``prev``'s from the shared frames' poses.

    Rotation: the chordal mean of ``R_prev R_cur^T`` over the shared frames; scale: the ratio of the
    centred camera positions' RMS spreads (Horn's symmetric scale: positive, and unbiased when both
    windows are noisy, where least squares shrinks towards 0 and can turn negative when the camera
    barely moves); translation: the centroids. Needs at least two shared frames whose camera centres
    differ (all on one point fixes no scale: :class:`DataError`).
    """
    shared = [f for f in cur.frame_ids if f in prev.index]
    if len(shared) < 2:
        raise DataError(
            f"{label} (frames {cur.frame_ids[0]}..{cur.frame_ids[-1]}) shares {len(shared)} frame(s) with"
            " the previous window; a fit from poses alone needs at least 2 (give depth, or more overlap)"
        )
    Pp = prev.poses[[prev.index[f] for f in shared]]
    Pc = cur.poses[[cur.index[f] for f in shared]]
    R = orthonormalize_rotation((Pp[:, :3, :3] @ Pc[:, :3, :3].transpose(-1, -2)).sum(0))
    p, c = Pp[:, :3, 3], Pc[:, :3, 3]
    p0, c0 = p - p.mean(0), (c - c.mean(0)) @ R.T
    spread_p, spread_c = p0.square().sum(-1).mean().sqrt(), c0.square().sum(-1).mean().sqrt()
    if not (spread_c > 1e-12 * c.abs().max().clamp_min(1.0) and spread_p > 0):
        raise DataError(
            f"{label}: the {len(shared)} shared frames have (almost) one camera centre, so their poses fix"
            " no scale; give depth or more overlap"
        )
    s = spread_p / spread_c
    fit = Similarity(s, R, p.mean(0) - s * (R @ c.mean(0)))
    rot, centres = _pose_agreement(prev, cur, shared, fit)
    return OverlapFit(fit, len(shared), len(shared), rot, centres, True, centres, "poses")


class TrajectoryChainer:
    """Incremental chaining: feed windows in order with :meth:`push`, get newly placed frames back.

    Args:
        align: ``"sim3"``, ``"depth"`` or ``"none"`` (see the module docstring).
        conf_quantile: pixels below this quantile of a frame's confidence (in either window) are ignored
            for alignment (VGGT-SLAM drops the lowest 25 %).
        max_points: at most this many correspondences (a regular subsample) per Sim(3) fit.
        min_points: fewer valid correspondences than this fall back to scale 1 with a warning.
        irls_iters: robust re-weighting steps of the Sim(3) fit (0: one plain weighted least-squares fit).
    """

    def __init__(
        self,
        align: str = "sim3",
        *,
        conf_quantile: float = 0.25,
        max_points: int = 50_000,
        min_points: int = 50,
        irls_iters: int = 3,
    ) -> None:
        if align not in CHAIN_ALIGNS:
            raise DataError(f"chaining align must be one of {CHAIN_ALIGNS}, got {align!r}")
        self.align = align
        self.fit_options = {
            "conf_quantile": conf_quantile,
            "max_points": max_points,
            "min_points": min_points,
            "irls_iters": irls_iters,
        }
        self._prev: WindowGeometry | None = None
        self._to_world = Similarity.identity()
        self._placed: set[int] = set()
        self.num_windows = 0
        self.scales: list[float] = []

    def push(self, frame_ids: Sequence[int] | Tensor, pred: WindowPrediction) -> list[ChainedFrame]:
        """Place window ``frame_ids`` ``(S,)``; returns the frames not placed by an earlier window."""
        ids = [int(f) for f in (frame_ids.tolist() if isinstance(frame_ids, Tensor) else frame_ids)]
        pred.validate(len(ids))
        if pred.intrinsics is None:
            raise DataError("WindowPrediction.intrinsics is needed for chaining (pass the window's K)")
        current = WindowGeometry(ids, pred.poses, pred.depth, pred.conf, pred.intrinsics)
        if self._prev is not None:
            fit = fit_overlap(
                self._prev, current, self.align, label=f"window {self.num_windows}", **self.fit_options
            )
            self._to_world = self._to_world.compose(fit.transform)
        to_world = self._to_world
        scale = float(to_world.s)
        world_poses = to_world.apply_poses(current.poses)
        out = []
        for i, f in enumerate(ids):
            if f in self._placed:
                continue
            self._placed.add(f)
            conf = None if pred.conf is None else pred.conf[i].detach().cpu()
            depth = pred.depth[i].detach().cpu() * scale
            out.append(ChainedFrame(f, world_poses[i], depth, conf, current.K[i], self.num_windows, scale))
        self._prev = current
        self.num_windows += 1
        self.scales.append(scale)
        return out


def chain_windows(
    stream: Iterable[tuple[Sequence[int] | Tensor, WindowPrediction]], align: str = "sim3", **options
) -> Iterator[ChainedFrame]:
    """Chain a stream of ``(frame_ids, WindowPrediction)`` into frames placed in one world frame.

    A pure function of its input (no model, no I/O); ``options`` go to :class:`TrajectoryChainer`.
    """
    chainer = TrajectoryChainer(align, **options)
    for frame_ids, pred in stream:
        yield from chainer.push(frame_ids, pred)
