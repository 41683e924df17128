"""A classical monocular visual odometry with OpenCV, used as a baseline for the learned trajectories.

Per consecutive frame pair: Shi-Tomasi corners tracked by pyramidal Lucas-Kanade with a
forward-backward check (re-detected when tracks thin out), then either

- a pure rotation, when one explains the tracks to within ``stationary_flow`` pixels (no measurable
  parallax: a stopped car, perhaps pitching as it brakes): the step keeps that rotation and gets zero
  translation (status ``stationary``), or
- an essential matrix by RANSAC on the known intrinsics (``cv2.findEssentialMat``) and the relative pose
  by the cheirality check (``cv2.recoverPose``). A monocular two-view fit has no scale, so every such
  step gets unit length (constant speed); evaluate under Sim(3).

A step that cannot be fitted (too few tracks, no essential matrix, too few inliers, an implausible
rotation, or a sudden swerve that the previous motion explains as well, see :func:`_prefer_previous`)
repeats the previous step's motion and is counted as a failure. Steps are chained into camera-to-world
poses in OpenCV axes with ``poses[0] = I``. Only essential-matrix inliers are tracked on, which drops
moving objects and bad tracks.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import torch

from gpa_adapt.baselines.params import VOParams
from gpa_adapt.baselines.tracking import detect_corners, to_grey_uint8, track_points
from gpa_adapt.baselines.two_view import StepFit, essential_inliers, fit_step
from gpa_adapt.errors import DataError

if TYPE_CHECKING:
    from gpa_adapt.data.sequence import FrameSequence

__all__ = ["STEP_STATUSES", "VOResult", "opencv_vo"]

STEP_STATUSES = (
    "ok",
    "stationary",
    "few_tracks",
    "no_model",
    "few_inliers",
    "large_rotation",
    "inconsistent",
)
"""Outcome of one frame step: fitted, judged stopped (rotation only, zero translation), or one of five
failures (the previous motion repeated)."""

_FAILED = frozenset(STEP_STATUSES[2:])


@dataclass(frozen=True)
class VOResult:
    """What :func:`opencv_vo` returns.

    Attributes:
        poses: ``(N, 4, 4)`` float64 camera-to-world, OpenCV axes, ``poses[0] = I``; steps of unit length
            (zero for stationary steps).
        status: ``(N-1,)`` outcome of step ``i -> i+1``, one of :data:`STEP_STATUSES`.
        tracks: ``(N-1,)`` int, points tracked through step ``i -> i+1`` (after the forward-backward check).
        inliers: ``(N-1,)`` int, inliers of the step's model: essential-matrix inliers passing the
            cheirality check, or the rotation fit's inliers of a stationary step (0 for too few tracks).
        seconds: wall-clock time of the whole run (frame reading included).
        params: the settings used.
    """

    poses: np.ndarray
    status: tuple[str, ...]
    tracks: np.ndarray
    inliers: np.ndarray
    seconds: float
    params: VOParams

    @property
    def failures(self) -> int:
        """Steps whose motion could not be fitted (the previous motion was repeated)."""
        return sum(s in _FAILED for s in self.status)

    @property
    def stationary(self) -> int:
        """Steps judged stopped (rotation only, zero translation)."""
        return self.status.count("stationary")

    def info(self) -> dict[str, Any]:
        """Plain summary for reports and JSON: counts per status, inlier statistics, time per frame."""
        fitted = self.inliers[np.asarray(self.status) == "ok"] if self.status else np.zeros(0)
        return {
            "frames": int(self.poses.shape[0]),
            "failures": self.failures,
            "stationary": self.stationary,
            "status_counts": dict(Counter(self.status)),
            "failed_steps": [i for i, s in enumerate(self.status) if s in _FAILED],
            "inliers_median": float(np.median(fitted)) if fitted.size else 0.0,
            "inliers_min": int(fitted.min()) if fitted.size else 0,
            "tracks_median": float(np.median(self.tracks)) if self.tracks.size else 0.0,
            "seconds_per_frame": self.seconds / max(int(self.poses.shape[0]), 1),
        }


def _check_sequence(sequence: FrameSequence) -> tuple[np.ndarray, torch.Tensor]:
    """Intrinsics ``(3, 3)`` float64 and the first frame ``(3, H, W)``, or a DataError."""
    name = getattr(sequence, "name", type(sequence).__name__)
    if len(sequence) < 2:
        raise DataError(f"opencv_vo needs a sequence of at least 2 frames; {name} has {len(sequence)}")
    K = sequence.K
    K = K.detach().cpu().double().numpy() if isinstance(K, torch.Tensor) else np.asarray(K, np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DataError(f"{name}: intrinsics K must be a finite (3, 3) matrix with fx, fy > 0, got {K}")
    first = sequence.frame(0)
    if first.ndim != 3 or first.shape[0] != 3:
        raise DataError(f"{name}: frame(0) must be (3, H, W) RGB, got shape {tuple(first.shape)}")
    return K, first


def _prefer_previous(
    fit: StepFit, previous: np.ndarray, p0: np.ndarray, p1: np.ndarray, K: np.ndarray, params: VOParams
) -> bool:
    """Whether to reject a fitted step for the previous motion ``T_prev→cur`` ``(4, 4)``.

    A car cannot swerve between frames, but an essential matrix picked from a near-degenerate (e.g.
    planar) configuration can. So a fit whose direction of travel (camera-centre displacement, in the
    previous camera) differs from the previous step's by more than ``params.max_direction_change_deg``
    is rejected when the previous motion still explains at least ``params.prior_share`` as many of
    the matches as the fit does; when it does not (the motion really changed, or the previous step was
    wrong), the fit is kept, so one bad step cannot lock the estimate in.
    """
    a = -fit.transform[:3, :3].T @ fit.transform[:3, 3]
    b = -previous[:3, :3].T @ previous[:3, 3]
    norms = float(np.linalg.norm(a) * np.linalg.norm(b))
    if norms < 1e-12 or float(a @ b) / norms >= np.cos(np.radians(params.max_direction_change_deg)):
        return False
    support = essential_inliers(previous, p0, p1, K, params.ransac_threshold).sum()
    own = essential_inliers(fit.transform, p0, p1, K, params.ransac_threshold).sum()
    return bool(support >= params.prior_share * own)


def opencv_vo(sequence: FrameSequence, params: VOParams | None = None, **overrides: Any) -> VOResult:
    """Run the classical monocular VO over ``sequence`` (see the module docstring).

    Args:
        sequence: a :class:`gpa_adapt.data.FrameSequence` (``len``, ``frame(i)`` ``(3, H, W)`` in [0, 1],
            ``K``).
        params: settings; default :meth:`VOParams.for_size` of the frames.
        **overrides: replace single fields of the settings (unknown names raise ConfigError).

    Returns:
        A :class:`VOResult` with poses ``(N, 4, 4)`` float64 and per-step diagnostics.
    """
    start = time.perf_counter()
    K, first = _check_sequence(sequence)
    size = (int(first.shape[1]), int(first.shape[2]))
    params = (params or VOParams.for_size(size)).replace(**overrides)
    # OpenCV's essential-matrix estimators seed their own generator per call (so runs are reproducible
    # already); fixing the global RNG as well keeps any other OpenCV randomness out of the results.
    cv2.setRNGSeed(0)
    n = len(sequence)
    poses = np.tile(np.eye(4), (n, 1, 1))
    status: list[str] = []
    tracks = np.zeros(n - 1, np.int64)
    inliers = np.zeros(n - 1, np.int64)
    last_step = np.eye(4)
    prev = to_grey_uint8(first)
    points = detect_corners(prev, params)
    for i in range(1, n):
        cur = to_grey_uint8(sequence.frame(i))
        if cur.shape != prev.shape:
            label = getattr(sequence, "name", type(sequence).__name__)
            raise DataError(
                f"{label}: frame {i} is {cur.shape[0]}x{cur.shape[1]}, frame 0 was {size[0]}x{size[1]}"
            )
        if len(points) < params.redetect_below:
            points = np.concatenate([points, detect_corners(prev, params, points)])
        kept, moved, _ = track_points(prev, cur, points, params)
        p0, p1 = points[kept], moved[kept]
        tracks[i - 1] = len(p0)
        if len(p0) < params.min_points:
            fit = StepFit("few_tracks", None, np.zeros(len(p0), bool))
        else:
            fit = fit_step(p0, p1, K, params)
            inliers[i - 1] = int(fit.inliers.sum())
        if fit.status == "ok" and _prefer_previous(fit, last_step, p0, p1, K, params):
            fit = StepFit("inconsistent", None, fit.inliers)
        step = last_step if fit.transform is None else fit.transform
        if fit.transform is not None:
            p1 = p1[fit.inliers]  # drop outliers (moving objects, bad tracks) from the next step's tracks
        status.append(fit.status)
        poses[i] = poses[i - 1] @ np.linalg.inv(step)
        last_step = step
        prev, points = cur, p1
    return VOResult(
        poses=poses,
        status=tuple(status),
        tracks=tracks,
        inliers=inliers,
        seconds=time.perf_counter() - start,
        params=params,
    )
