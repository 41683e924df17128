"""Which loops may enter the pose graph: a drift test, pairwise consistency with support, conflicts.

All tests run on the odometry-only (chained) solution, before any loop touches the map. Each bound
is the larger of two: a distance prior (a fraction of the distance travelled, as visual odometry
drifts with distance: the KITTI ``t_rel`` metric) and the odometry's own uncertainty, propagated
from the overlap edges' sigmas along the chain (:class:`ChainUncertainty`: ``sigmas`` standard
deviations for pairs of loops, one fewer for a single loop's drift test). The second matters where
the odometry knows it is lost: pose-only windows through a stop fix no scale, the chain after it can
be off by a large factor, and a true loop across it asks for a correction far beyond any distance
prior that is still tight enough to be useful elsewhere.

1. **Drift test** (``max_drift``; None leaves it out): the correction a loop asks for (how far it
   moves camera ``j`` from where the chain puts it) must be within the bound for the odometry between
   its frames, the distance prior being ``max_drift`` of the distance travelled plus two window
   lengths. Two places ``P`` metres apart along a straight road that look alike ask for a correction
   of about ``P`` over ``P`` metres.
2. **Pairwise consistency** (PCM, Mangelson et al., ICRA 2018), between loops whose ends are near
   each other (both within ``support_radius`` windows): loop ``a`` predicts where camera ``j_b`` is
   through the short odometry from ``j_a`` to ``j_b``; loop ``b`` predicts it directly. They must agree
   within the bound for the odometry between their ends (``i_a..i_b`` plus ``j_a..j_b``, the distance
   prior ``tolerance`` of it plus two window lengths) and both loops' own noise. Between nearby loops
   the odometry is short, so this test is tight whatever the long-range drift. Far-apart loops are not
   compared: whether they agree depends on the long-range drift, which the solve weighs (a loop the
   solved graph cannot fit is dropped afterwards, see :mod:`~gpa_adapt.inference.graph_closure`).
3. **Support**: a revisit shows as several loops along the shared stretch of road; a loop needs at
   least ``min_support`` nearby consistent loops (itself included). A lone wrong match has none (the
   temporal consistency check of place recognition, e.g. ORB-SLAM's three consecutive keyframes).
4. **Conflicts**: where supported loops near each other disagree (a look-alike place next to a true
   revisit), the loop with the most disagreements is dropped, repeatedly, until none is left (a
   greedy vertex cover of the conflict graph: it grows with the number of conflicts, where the exact
   maximum clique it replaces took minutes on a few hundred loops with 30 % wrong ones).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["ChainUncertainty", "LoopSelection", "select_loops"]


def _sim_parts(M: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Scale ``(...)``, rotation ``(..., 3, 3)``, translation ``(..., 3)`` of Sim(3) matrices ``[sR | t]``."""
    s = torch.linalg.det(M[..., :3, :3]).abs() ** (1.0 / 3.0)
    return s, M[..., :3, :3] / s[..., None, None], M[..., :3, 3]


def _sim_inverse(M: Tensor) -> Tensor:
    """Inverse of Sim(3) matrices ``(..., 4, 4)``."""
    s, R, t = _sim_parts(M)
    out = torch.zeros_like(M)
    out[..., :3, :3] = R.transpose(-1, -2) / s[..., None, None]
    out[..., :3, 3] = -(R.transpose(-1, -2) @ t[..., None])[..., 0] / s[..., None]
    out[..., 3, 3] = 1.0
    return out


@dataclass(frozen=True)
class ChainUncertainty:
    """The chained trajectory's uncertainty between windows, as prefix sums over the overlap edges.

    Edge ``k`` (window ``k`` to ``k + 1``) adds ``A_k`` (its translation variance, summed over axes, in
    world units squared) to the position of every later camera, plus ``B_k |p - c_k|^2`` for a camera at
    ``p`` (its rotation variance, two thirds of the sum over axes since a rotation moves a point only
    across the lever, plus its log-scale variance), with ``c_k`` where the edge sits in the world. A
    scale error is a factor, not a sum: :meth:`bound` widens the first-order bound by
    ``(exp(n s) - 1) / (n s)`` for ``n`` sigmas of the segment's total log-scale deviation ``s``.
    """

    A: Tensor  # (E + 1,) prefix sums
    B: Tensor  # (E + 1,)
    Bc: Tensor  # (E + 1, 3)
    Bcc: Tensor  # (E + 1,)
    S: Tensor  # (E + 1,) log-scale variance

    @staticmethod
    def from_edges(sigmas: Tensor, node_scale: Tensor, positions: Tensor) -> ChainUncertainty:
        """Edges' ``sigmas`` ``(E, 7)`` (in the later node's units, gtsam order), the nodes' chained scales
        ``(E + 1,)`` (world units per node unit) and the edges' world positions ``(E, 3)``."""
        A = sigmas[:, 3:6].square().sum(-1) * node_scale[1:].square()
        S = sigmas[:, 6].square()
        B = sigmas[:, :3].square().sum(-1) * (2.0 / 3.0) + S

        def prefix(x: Tensor) -> Tensor:
            return torch.cat([x.new_zeros((1, *x.shape[1:])), x.cumsum(0)])

        Bcc = prefix(B * positions.square().sum(-1))
        return ChainUncertainty(prefix(A), prefix(B), prefix(B[:, None] * positions), Bcc, prefix(S))

    def bound(self, window_a: Tensor, window_b: Tensor, at: Tensor, own: Tensor, sigmas: float) -> Tensor:
        """``sigmas`` deviations ``(...)`` of the position of a camera at ``at`` ``(..., 3)`` in window
        ``window_b`` relative to one in window ``window_a`` (broadcast), through the chain between, plus
        ``own`` (a further variance)."""
        lo, hi = torch.minimum(window_a, window_b), torch.maximum(window_a, window_b)
        A, B = self.A[hi] - self.A[lo], self.B[hi] - self.B[lo]
        Bc, Bcc = self.Bc[hi] - self.Bc[lo], self.Bcc[hi] - self.Bcc[lo]
        variance = (A + B * at.square().sum(-1) - 2 * (Bc * at).sum(-1) + Bcc).clamp_min(0) + own
        spread = sigmas * (self.S[hi] - self.S[lo]).clamp_min(0).sqrt()
        widen = torch.where(spread > 1e-6, torch.expm1(spread) / spread.clamp_min(1e-6), 1.0)
        return sigmas * variance.sqrt() * widen


@dataclass
class LoopSelection:
    """``accepted``: indices of the kept loops; ``reasons`` per loop (``"accepted"``, ``"drift"``,
    ``"unsupported"``, ``"inconsistent"``); ``correction`` ``(L,)``: each loop's correction as a fraction
    of the distance travelled between its frames; ``supports`` ``(L, L)`` bool: which loops are near and
    consistent with which (the diagonal of every loop that passed the drift test is True)."""

    accepted: list[int]
    reasons: list[str]
    correction: Tensor
    supports: Tensor


def _drop_conflicts(conflict: Tensor, support: Tensor) -> Tensor:
    """``(M,)`` bool: the loops kept after repeatedly dropping the one with the most conflicts (ties:
    the least ``support``, then the latest)."""
    keep = torch.ones(conflict.shape[0], dtype=torch.bool)
    while True:
        count = (conflict & keep[None] & keep[:, None]).sum(1)
        if count.numel() == 0 or int(count.max()) == 0:
            return keep
        worst = torch.nonzero(count == count.max())[:, 0]
        worst = worst[support[worst] == support[worst].min()]
        keep[int(worst[-1])] = False


def select_loops(
    camera_i: Tensor,
    camera_j: Tensor,
    relative: Tensor,
    window_i: Tensor,
    window_j: Tensor,
    travelled_i: Tensor,
    travelled_j: Tensor,
    window_path: float,
    uncertainty: ChainUncertainty | None = None,
    loop_variance: Tensor | None = None,
    *,
    tolerance: float = 0.2,
    max_drift: float | None = 0.5,
    min_support: int = 2,
    support_radius: float = 8.0,
    sigmas: float = 3.0,
) -> LoopSelection:
    """Apply the tests of the module docstring to ``L`` loops.

    Args:
        camera_i, camera_j: ``(L, 4, 4)`` odometry (chained) camera-to-world Sim(3) of each loop's frames.
        relative: ``(L, 4, 4)`` each loop's Sim(3) from camera ``j`` into camera ``i`` (in those cameras'
            units).
        window_i, window_j: ``(L,)`` home window index of each loop's frames.
        travelled_i, travelled_j: ``(L,)`` distance travelled from the first frame to each loop frame,
            along the chained trajectory.
        window_path: the typical distance travelled within one window.
        uncertainty, loop_variance: the chain's uncertainty and each loop's own expected squared position
            error ``(L,)`` (world units); None: distance priors only.
    """
    count = relative.shape[0]
    predicted_j = camera_i @ relative  # where each loop puts camera j
    travelled = (travelled_j - travelled_i).abs()
    correction = (predicted_j[:, :3, 3] - camera_j[:, :3, 3]).norm(dim=-1)
    own = torch.zeros(count, dtype=torch.float64) if loop_variance is None else loop_variance
    reasons = ["drift"] * count
    if max_drift is None:
        kept = torch.arange(count)
    else:
        bound = max_drift * (travelled + 2 * window_path)
        if uncertainty is not None:  # one fewer sigma: a single loop has no other loop to check it
            bound = torch.maximum(
                bound, uncertainty.bound(window_i, window_j, camera_j[:, :3, 3], own, sigmas - 1)
            )
        kept = torch.nonzero(correction <= bound)[:, 0]
    # camera j_b through loop a and the odometry j_a -> j_b, against loop b's own prediction
    through = predicted_j[kept] @ _sim_inverse(camera_j[kept])  # loop a's correction, world -> world
    centres = camera_j[kept][:, :3, 3]
    via_a = torch.einsum("aij,bj->abi", through[:, :3, :3], centres) + through[:, None, :3, 3]
    gap = (via_a - predicted_j[kept][None, :, :3, 3]).norm(dim=-1)
    ti, tj = travelled_i[kept], travelled_j[kept]
    seg_i, seg_j = (ti[:, None] - ti[None]).abs(), (tj[:, None] - tj[None]).abs()
    allowed = tolerance * (seg_i + seg_j + 2 * window_path)
    wi, wj = window_i[kept], window_j[kept]
    if uncertainty is not None:
        pair = own[kept][:, None] + own[kept][None]
        side_i = uncertainty.bound(wi[:, None], wi[None], camera_i[kept][None, :, :3, 3], 0 * pair, sigmas)
        side_j = uncertainty.bound(wj[:, None], wj[None], centres[None], pair, sigmas)
        allowed = torch.maximum(allowed, torch.hypot(side_i, side_j))
    consistent = (gap <= allowed) & (gap.transpose(0, 1) <= allowed)
    near = ((wi[:, None] - wi[None]).abs() <= support_radius) & (
        (wj[:, None] - wj[None]).abs() <= support_radius
    )
    support = (consistent & near).sum(1)
    supported = support >= min_support  # the diagonal counts the loop itself
    for n in kept[~supported].tolist():
        reasons[n] = "unsupported"
    members = kept[supported]
    conflict = (near & ~consistent)[supported][:, supported]
    keep = _drop_conflicts(conflict, support[supported])
    accepted = members[keep].tolist()
    for n in members.tolist():
        reasons[n] = "inconsistent"
    for n in accepted:
        reasons[n] = "accepted"
    supports = torch.zeros(count, count, dtype=torch.bool)
    supports[kept[:, None], kept[None]] = consistent & near
    return LoopSelection(sorted(accepted), reasons, correction / travelled.clamp_min(1e-300), supports)
