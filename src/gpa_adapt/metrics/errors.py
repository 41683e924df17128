"""Per-frame, per-pair and per-segment trajectory errors (the raw numbers behind ATE, RPE and t_rel).

All functions take camera-to-world poses ``(N, 4, 4)`` of the estimate and the reference, already
associated frame by frame, and return float64 tensors; statistics are taken by the callers. Relative
poses use the general matrix inverse (as the KITTI devkit and kitti-odom-eval do), not ``R^T``, so that
rotations stored with rounding error give the same numbers as the reference evaluators.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from gpa_adapt.errors import DataError

__all__ = [
    "KITTI_SEGMENT_LENGTHS",
    "devkit_rotation_angle",
    "error_statistics",
    "kitti_segment_errors",
    "path_length",
    "position_errors",
    "relative_pose_errors",
    "rpe_pairs",
]

KITTI_SEGMENT_LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
"""Segment lengths in metres of the KITTI odometry devkit."""


def devkit_rotation_angle(R: Tensor) -> Tensor:
    """Angle in radians ``(...)`` of ``(..., 3, 3)`` as the KITTI devkit, kitti-odom-eval and evo compute it.

    ``acos(clamp((trace(R) - 1) / 2, -1, 1))`` on the matrix as given (no re-orthonormalisation), so that
    published numbers are reproduced exactly; for tiny angles it is sensitive to rounding in the files.
    """
    cos = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    return torch.acos(cos.clamp(-1.0, 1.0))


def _check_pair(est: Tensor, gt: Tensor) -> tuple[Tensor, Tensor]:
    if est.shape != gt.shape or est.ndim != 3 or est.shape[1:] != (4, 4):
        raise DataError(
            f"estimate and reference must be associated (N, 4, 4) poses, got {tuple(est.shape)}"
            f" and {tuple(gt.shape)}"
        )
    return est.to(torch.float64), gt.to(device=est.device, dtype=torch.float64)


def position_errors(est: Tensor, gt: Tensor) -> Tensor:
    """Absolute position errors ``(N,)`` in metres (evo APE, translation part)."""
    est, gt = _check_pair(est, gt)
    return (est[:, :3, 3] - gt[:, :3, 3]).norm(dim=-1)


def path_length(poses: Tensor) -> Tensor:
    """Cumulative distance travelled ``(N,)`` along camera positions, starting at 0."""
    steps = (poses[1:, :3, 3] - poses[:-1, :3, 3]).to(torch.float64).norm(dim=-1)
    return torch.cat([steps.new_zeros(1), steps.cumsum(0)])


def rpe_pairs(
    poses: Tensor, delta: float, unit: str = "f", *, all_pairs: bool = False
) -> tuple[Tensor, Tensor]:
    """Index pairs ``(i, j)`` (two ``(M,)`` tensors) for relative errors, following evo.

    ``unit="f"``: ``j = i + delta`` frames; ``unit="m"``: ``j`` is the first frame at least ``delta`` metres
    of path after ``i`` and the pair is kept if that path is within 10 % of ``delta``. Without
    ``all_pairs`` the pairs are consecutive and non-overlapping ((0, d), (d, 2d), ...).
    """
    n = poses.shape[0]
    if delta <= 0:
        raise DataError(f"RPE delta must be positive, got {delta}")
    if unit == "f":
        step = int(delta)
        if step != delta:
            raise DataError(f"RPE delta in frames must be an integer, got {delta}")
        starts = torch.arange(0, max(n - step, 0), 1 if all_pairs else step)
        return starts, starts + step
    if unit != "m":
        raise DataError(f"RPE delta unit must be 'f' (frames) or 'm' (metres), got {unit!r}")
    dist = path_length(poses)
    ends = torch.searchsorted(dist, dist + delta)
    valid = ends < n
    ok = valid.clone()
    ok[valid] = (dist[ends[valid]] - dist[valid]) <= delta * 1.1
    if all_pairs:
        starts = torch.nonzero(ok)[:, 0]
        return starts, ends[starts]
    chain_i, chain_j = [], []
    i = 0
    ends_list = ends.tolist()
    ok_list = ok.tolist()
    while i < n and ends_list[i] < n:
        if ok_list[i]:
            chain_i.append(i)
            chain_j.append(ends_list[i])
        i = ends_list[i]
    return torch.tensor(chain_i, dtype=torch.long), torch.tensor(chain_j, dtype=torch.long)


def relative_pose_errors(
    est: Tensor, gt: Tensor, delta: float = 1, unit: str = "f", *, all_pairs: bool = False
) -> tuple[Tensor, Tensor]:
    """Relative translation (m) and rotation (degrees) errors ``(M,)`` over pairs from :func:`rpe_pairs`.

    ``E = inv(inv(G_i) G_j) @ (inv(P_i) P_j)`` with ``P`` the estimate, ``G`` the reference (evo's
    convention); pairs are chosen on the estimate's path, as evo does.
    """
    est, gt = _check_pair(est, gt)
    i, j = rpe_pairs(est, delta, unit, all_pairs=all_pairs)
    if i.numel() == 0:
        raise DataError(f"trajectory of {est.shape[0]} poses is too short for an RPE delta of {delta} {unit}")
    rel_est = torch.linalg.inv(est[i]) @ est[j]
    rel_gt = torch.linalg.inv(gt[i]) @ gt[j]
    E = torch.linalg.inv(rel_gt) @ rel_est
    return E[:, :3, 3].norm(dim=-1), torch.rad2deg(devkit_rotation_angle(E[:, :3, :3]))


def kitti_segment_errors(
    est: Tensor,
    gt: Tensor,
    lengths: tuple[float, ...] = KITTI_SEGMENT_LENGTHS,
    step: int = 10,
    *,
    allow_empty: bool = False,
) -> tuple[Tensor, Tensor, Tensor]:
    """KITTI devkit segment errors: translation (m/m) and rotation (rad/m) per segment, and segment length.

    Segments start every ``step`` frames; for each length ``L`` the segment ends at the first frame whose
    reference path distance exceeds the start's by more than ``L``. ``E = inv(inv(P_f) P_l) @ (inv(G_f)
    G_l)``; errors are ``|t(E)| / L`` and ``angle(E) / L``. Raises :class:`DataError` when the reference
    is shorter than every segment length (unless ``allow_empty``, then empty tensors come back).
    """
    est, gt = _check_pair(est, gt)
    n = gt.shape[0]
    dist = path_length(gt)
    starts = torch.arange(0, n, step)
    seg = torch.tensor(lengths, dtype=torch.float64)
    first = starts[:, None].expand(-1, len(lengths)).reshape(-1)
    length = seg[None, :].expand(len(starts), -1).reshape(-1)
    last = torch.searchsorted(dist, dist[first] + length, right=True)
    keep = last < n
    first, last, length = first[keep], last[keep], length[keep]
    if first.numel() == 0:
        if allow_empty:
            empty = torch.zeros(0, dtype=torch.float64)
            return empty, empty, empty
        raise DataError(
            f"trajectory path of {dist[-1].item():.1f} m ({n} poses) is too short for KITTI segments of"
            f" {min(lengths):g}..{max(lengths):g} m"
        )
    rel_est = torch.linalg.inv(est[first]) @ est[last]
    rel_gt = torch.linalg.inv(gt[first]) @ gt[last]
    E = torch.linalg.inv(rel_est) @ rel_gt
    return E[:, :3, 3].norm(dim=-1) / length, devkit_rotation_angle(E[:, :3, :3]) / length, length


def error_statistics(errors: Tensor) -> dict[str, float]:
    """``rmse``, ``mean``, ``median``, ``std`` (population), ``min``, ``max`` of ``(N,)`` errors."""
    if errors.numel() == 0:
        nan = math.nan
        return {"rmse": nan, "mean": nan, "median": nan, "std": nan, "min": nan, "max": nan}
    e = errors.to(torch.float64)
    return {
        "rmse": torch.sqrt((e * e).mean()).item(),
        "mean": e.mean().item(),
        "median": e.median().item() if e.numel() % 2 else e.quantile(0.5).item(),
        "std": e.std(correction=0).item(),
        "min": e.min().item(),
        "max": e.max().item(),
    }
