"""How much each edge of the window pose graph is worth: sigmas from a per-step noise model.

A window's poses are relative to its first frame, so the pose of row ``r`` carries the noise of ``r``
steps (a random walk); an overlap edge is fitted to the shared frames, at rows ``7..9`` of the
earlier window and ``0..2`` of the later one for windows of 10 sharing 3, so its error is mostly the
earlier window's walk up to the shared frames, not how well the shared frames agree. The model:

- **per-step noise**, pooled over the whole sequence from how the shared frames disagree after each
  fit (the residual of two independent walks over ``n`` shared frames has, per frame, the variance of
  ``(n^2 - 1) / n`` steps): rotation ``sigma_r`` in radians, camera-centre noise ``sigma_p`` in world
  units (the chained trajectory's, so that a slow window, whose own unit is small, is not taken for a
  precise one); medians, so a few bad windows do not move them. An edge whose own shared frames
  disagree more keeps its own centre noise: a stopped camera's window is only as wide as its noise,
  and the chain's scale there, which turns world units into the window's, is what is in doubt;
- **rotation and translation** of an overlap edge: ``sqrt(A_prev + A_cur)`` steps of that noise, where
  ``A`` is the walk variance of the mean of the shared rows (``sum min(r, r') / n^2``, about 7.6 for
  rows 7..9 and 0.6 for rows 0..2), i.e. how far the shared frames lie from each window's first frame;
- **scale**, by how it was fixed: from the camera centres (pose-only fits), the first-order variance
  of the ratio of the centred shared centres' spreads under that walk (large when the camera hardly
  moves: a stop fixes no scale); from depth, the fit's own point residual (the depth ratio does not
  depend on motion); not fitted (scale set to 1): 1, i.e. unknown;
- **loop edges** join the home windows of their frames, so they carry the home windows' walks up to
  those rows plus the loop measurement's own error, taken as that of a typical overlap edge divided by
  the loop's ``weight``.

All sigmas are in gtsam's Sim(3) tangent order (rotation 3, translation 3, log-scale 1) and in the
normalised units of the edge's second node (translations over the window's length).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["EDGE_RECORD", "NoiseModel", "edge_record", "loop_sigmas", "overlap_sigmas"]

EDGE_RECORD = 9
"""Length of one overlap edge's record (see :func:`edge_record`)."""

_SCALE_FROM = {"none": 0.0, "poses": 1.0, "depth": 2.0}


def _walk_variance(rows: list[int]) -> float:
    """Variance, in steps, of the mean of a unit random walk (started at row 0) over ``rows``."""
    r = torch.tensor(rows, dtype=torch.float64)
    return float(torch.minimum(r[:, None], r[None]).sum()) / len(rows) ** 2


def _spread_factor(centres: Tensor) -> float:
    """``G``: ``Var(d spread / spread) = G sigma^2`` for a walk of steps ``sigma`` through ``centres``.

    First order: ``d spread / spread = sum p_f . d p_f / sum |p_f|^2`` with ``p`` the centred centres and
    ``d p_f`` the walk up to frame ``f``; step ``s`` moves every later frame, hence ``Q_s = sum_{f > s} p_f``.
    """
    p = centres - centres.mean(0)
    total = float(p.square().sum())
    if not total > 0:
        return math.inf
    tails = p.flip(0).cumsum(0).flip(0)[1:]  # Q_s for s = 0 .. n - 2
    return float(tails.square().sum()) / total**2


def edge_record(
    rot_rms: float,
    centre_rms: float,
    depth_rms: float,
    scale_from: str,
    prev_rows: list[int],
    cur_rows: list[int],
    prev_centres: Tensor,
    cur_centres: Tensor,
) -> Tensor:
    """``(EDGE_RECORD,)`` what an overlap fit says about its own noise, in the windows' normalised units.

    ``centre_rms`` / ``depth_rms``: the fit's camera-centre and point residuals over the earlier window's
    length; ``prev_rows`` / ``cur_rows``: the shared frames' rows in the two windows (in the same frame
    order); ``prev_centres`` / ``cur_centres`` ``(n, 3)``: their normalised camera centres.
    """
    n = len(prev_rows)
    return torch.tensor(
        [
            rot_rms,
            centre_rms,
            n,
            _walk_variance(prev_rows),
            _walk_variance(cur_rows),
            _spread_factor(prev_centres) if n > 1 else math.inf,
            _spread_factor(cur_centres) if n > 1 else math.inf,
            _SCALE_FROM[scale_from],
            depth_rms / math.sqrt(n),
        ],
        dtype=torch.float64,
    )


@dataclass(frozen=True)
class NoiseModel:
    """Pooled per-step noise: ``rotation`` (radians) and ``centre`` (world units) standard deviations per
    axis, and the chained scale of every node (world units per normalised unit) they are turned into
    node units with."""

    rotation: float
    centre: float
    node_scale: Tensor

    @staticmethod
    def pool(records: Tensor, node_scale: Tensor, floor: float) -> NoiseModel:
        """Medians over the overlap edges ``records`` ``(E, EDGE_RECORD)`` (edge ``k`` joins nodes ``k``,
        ``k + 1``). With nothing to pool (single-frame overlaps, or shared frames that agree exactly),
        both are ``floor`` (in world units for the centre noise: times the median node scale); the edges'
        sigmas are floored by :func:`overlap_sigmas`.
        """
        usable = records[:, 2] > 1
        rotation, centre = _per_step(records)
        rotation, centre = rotation[usable], (centre * node_scale[:-1])[usable]
        unit = float(node_scale.median()) if len(node_scale) else 1.0
        rot = float(rotation.nanmedian()) if len(rotation) else math.nan
        cen = float(centre.nanmedian()) if len(centre) else math.nan
        rot = rot if math.isfinite(rot) and rot > 0 else floor
        cen = cen if math.isfinite(cen) and cen > 0 else floor * unit
        return NoiseModel(rot, cen, node_scale)


def _per_step(records: Tensor) -> tuple[Tensor, Tensor]:
    """Per-step rotation (radians) and centre (earlier window's units) noise ``(E,)`` each, from each
    fit's own residuals (NaN without two shared frames)."""
    n = records[:, 2]
    factor = torch.where(n > 1, n / (n.square() - 1).clamp_min(1), torch.nan).sqrt()
    # the centred residual also lost what the fit took from the 3 (n - 1) walk dimensions: the scale,
    # and for a fit to the camera centres themselves the two rotations across their line
    dims = 3 * (n - 1)
    lost = torch.where(records[:, 7] == _SCALE_FROM["poses"], 3.0, 1.0)
    return records[:, 0] * factor, records[:, 1] * factor * (dims / (dims - lost).clamp_min(1)).sqrt()


def overlap_sigmas(records: Tensor, noise: NoiseModel, floor: float) -> Tensor:
    """``(E, 7)`` sigmas of the overlap edges (module docstring), in the later node's units."""
    s_prev, s_cur = noise.node_scale[:-1], noise.node_scale[1:]
    steps = (records[:, 3] + records[:, 4]).sqrt()
    rot = noise.rotation * steps
    # centre noise in each window's units: the pooled world noise, or the fit's own where that is
    # larger (a stopped camera's window is as wide as its noise, whatever the chain's scale says)
    _, own = _per_step(records)
    own = own.nan_to_num(0.0)
    prev = torch.maximum(noise.centre / s_prev, own)
    cur = torch.maximum(noise.centre / s_cur, own * s_prev / s_cur)
    trans = cur * steps
    from_poses = (records[:, 5] * prev.square() + records[:, 6] * cur.square()).sqrt()
    kind = records[:, 7]
    scale = torch.where(kind == _SCALE_FROM["poses"], from_poses, records[:, 8].clamp_min(floor))
    scale = torch.where(
        kind == _SCALE_FROM["none"], torch.ones_like(scale), scale.nan_to_num(1.0).clamp(floor, 1.0)
    )
    out = torch.stack([rot, rot, rot, trans, trans, trans, scale], dim=-1)
    return out.clamp_min(floor)


def loop_sigmas(
    rows_i: Tensor, rows_j: Tensor, node_j: Tensor, weight: Tensor, typical: Tensor, noise: NoiseModel
) -> Tensor:
    """``(L, 7)`` sigmas of loop edges between frames at rows ``rows_i`` / ``rows_j`` of their home windows
    (the second one, ``node_j``, gives the units): the home windows' walks plus ``typical`` ``(7,)`` (a
    typical overlap edge's sigmas, log-scale like translation) over ``sqrt(weight)``."""
    steps = (rows_i + rows_j).to(torch.float64)
    walk_rot = noise.rotation**2 * steps
    walk_trans = (noise.centre / noise.node_scale[node_j]).square() * steps
    own = typical.square()[None] / weight.to(torch.float64)[:, None]
    walk = torch.stack([walk_rot] * 3 + [walk_trans] * 3 + [walk_trans * 0], dim=-1)
    return (walk + own).sqrt()
