"""Closing loops on a chained window graph: which loops enter, their information, the solve, the gate.

:func:`close_loops` is :meth:`PoseGraph.optimize <gpa_adapt.inference.PoseGraph.optimize>` minus the
bookkeeping of windows and frames:

1. the overlap edges get their sigmas (:mod:`~gpa_adapt.inference.graph_information`: a per-step
   noise model, ``information="walk"``; or ``"residual"``: each fit's own residual over the square
   root of its shared frames, as before, kept for the ablation);
2. loops are selected on the chained solution (:mod:`~gpa_adapt.inference.loop_selection`);
3. the graph is solved (:mod:`~gpa_adapt.inference.graph_solver`: staged initial guess, Gaussian
   Levenberg-Marquardt unless a kernel or rescaling is asked for);
4. **residual gate**: a loop the solved graph cannot fit (whitened residual above ``residual_gate``
   times the larger of 1 and the loops' median residual over that of a 7-dimensional standard normal:
   relative to what the right loops show, since a systematic drift leaves every loop above its own
   sigmas) is dropped and the graph solved again, the worst first,
   until every loop left fits; a loop whose support (step 2) was only dropped loops goes with them.
   The selection only compares loops near each other; this catches what contradicts the rest of the
   map. With right loops nothing is dropped, so the solve stays the Gaussian one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from gpa_adapt.errors import ConfigError
from gpa_adapt.inference.graph_information import NoiseModel, loop_sigmas, overlap_sigmas
from gpa_adapt.inference.graph_solver import (
    MEDIAN_CHI_7,
    SOLVER_GROUPS,
    SOLVER_INITS,
    SOLVER_KERNELS,
    GraphEdge,
    solve_graph,
    whitened_residuals,
)
from gpa_adapt.inference.loop_selection import ChainUncertainty, _sim_inverse, _sim_parts, select_loops

__all__ = ["INFORMATION_MODELS", "ClosureResult", "GraphSettings", "LoopInput", "close_loops"]

INFORMATION_MODELS = ("walk", "residual")


@dataclass(frozen=True)
class GraphSettings:
    """How :class:`~gpa_adapt.inference.PoseGraph` weighs, selects and solves (see its docstring)."""

    information: str = "walk"
    group: str = "sim3"
    init: str = "staged"
    loop_kernel: str = "none"
    kernel_width: float = 3.75
    rescale: bool = False
    tolerance: float = 0.2
    max_drift: float | None = 0.5
    min_support: int = 2
    support_radius: float = 8.0
    residual_gate: float | None = 5.0
    min_sigma: float = 1e-3
    max_iterations: int = 100

    def __post_init__(self) -> None:
        choices = {
            "information": INFORMATION_MODELS,
            "group": SOLVER_GROUPS,
            "init": SOLVER_INITS,
            "loop_kernel": SOLVER_KERNELS,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ConfigError(f"PoseGraph {name} must be one of {allowed}, got {getattr(self, name)!r}")
        positive = [
            "kernel_width",
            "tolerance",
            "support_radius",
            "min_sigma",
            "min_support",
            "max_iterations",
        ]
        positive += [n for n in ("max_drift", "residual_gate") if getattr(self, n) is not None]
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, int | float) and 0 < value < math.inf):
                raise ConfigError(f"PoseGraph {name} must be a positive number, got {value!r}")
        for name in ("min_support", "max_iterations"):
            if not isinstance(getattr(self, name), int):
                raise ConfigError(f"PoseGraph {name} must be an integer, got {getattr(self, name)!r}")
        if not isinstance(self.rescale, bool):
            raise ConfigError(f"PoseGraph rescale must be True or False, got {self.rescale!r}")


@dataclass
class LoopInput:
    """Loops in node terms: ``Z`` ``(L, 4, 4)`` the Sim(3) between home windows ``a``, ``b`` ``(L,)``
    (``X_a^-1 X_b``), frames at rows ``row_a``, ``row_b`` ``(L,)``, ``weight`` ``(L,)``; for the selection,
    ``relative`` ``(L, 4, 4)`` camera ``j`` into camera ``i`` (normalised), ``camera_i``, ``camera_j``
    ``(L, 4, 4)`` the frames' chained camera-to-world Sim(3) and ``travelled_i``, ``travelled_j`` ``(L,)``
    the chained distance travelled from the first frame to them."""

    Z: Tensor
    a: Tensor
    b: Tensor
    row_a: Tensor
    row_b: Tensor
    weight: Tensor
    relative: Tensor
    camera_i: Tensor
    camera_j: Tensor
    travelled_i: Tensor
    travelled_j: Tensor


@dataclass
class ClosureResult:
    """Solved nodes, each loop's verdict (``reasons``), residual and correction, and ``stats``."""

    nodes: list[Tensor]
    reasons: list[str]
    residuals: Tensor
    corrections: Tensor
    stats: dict[str, float] = field(default_factory=dict)


def _edges(a: Tensor, b: Tensor, Z: Tensor, sigmas: Tensor) -> list[GraphEdge]:
    return [GraphEdge(int(a[k]), int(b[k]), Z[k], sigmas[k]) for k in range(len(a))]


def close_loops(
    X0: list[Tensor],
    edge_Z: Tensor,
    edge_sigmas: Tensor,
    edge_records: Tensor,
    loops: LoopInput | None,
    window_path: float,
    settings: GraphSettings,
    first_length: float = 1.0,
) -> ClosureResult:
    """Steps 1-4 of the module docstring on the chain ``X0`` (``(4, 4)`` Sim(3) nodes) with overlap
    edges ``k -> k + 1`` (``edge_Z`` ``(E, 4, 4)``; residual sigmas ``edge_sigmas`` ``(E, 7)``; fit records
    ``edge_records``, see :func:`~gpa_adapt.inference.graph_information.edge_record`); ``window_path``:
    the typical chained distance travelled in one window; ``first_length``: window 0's length, to report
    the noise in the output's units."""
    node_scale = _sim_parts(torch.stack(X0))[0]
    noise = NoiseModel.pool(edge_records, node_scale, settings.min_sigma)
    if settings.information == "walk":
        sigmas = overlap_sigmas(edge_records, noise, settings.min_sigma)
    else:
        sigmas = edge_sigmas
    index = torch.arange(len(edge_Z))
    odometry = _edges(index, index + 1, edge_Z, sigmas)
    # per-step noise as the output reports it: the world is window 0's (normalised) units, times its length
    stats = {"rotation_per_step": noise.rotation, "centre_per_step": noise.centre * first_length}
    count = 0 if loops is None else len(loops.a)
    if count == 0:
        return ClosureResult(X0, [], torch.zeros(0), torch.zeros(0), {**stats, "loops_accepted": 0})
    typical = sigmas.median(0).values.clone()
    typical[6] = typical[3]  # a loop measures scale as well as translation
    if settings.information == "walk":
        loop_sig = loop_sigmas(loops.row_a, loops.row_b, loops.b, loops.weight, typical, noise)
    else:
        loop_sig = typical[None].expand(count, 7) / loops.weight[:, None].sqrt()
    positions = torch.stack(X0)[1:, :3, 3]
    uncertainty = ChainUncertainty.from_edges(sigmas, node_scale, positions)
    own = loop_sig[:, 3:6].square().sum(-1) * node_scale[loops.b].square()
    selection = select_loops(
        loops.camera_i,
        loops.camera_j,
        loops.relative,
        loops.a,
        loops.b,
        loops.travelled_i,
        loops.travelled_j,
        window_path,
        uncertainty,
        own,
        tolerance=settings.tolerance,
        max_drift=settings.max_drift,
        min_support=settings.min_support,
        support_radius=settings.support_radius,
    )
    reasons = list(selection.reasons)
    every = _edges(loops.a, loops.b, loops.Z, loop_sig)
    kept = list(selection.accepted)
    solve = {
        "group": settings.group,
        "init": settings.init,
        "kernel": settings.loop_kernel,
        "width": settings.kernel_width,
        "rescale": settings.rescale,
        "max_iterations": settings.max_iterations,
    }
    X, odometry_factor, loop_factor = solve_graph(X0, odometry, [every[n] for n in kept], **solve)
    rounds = 0
    while settings.residual_gate is not None and kept:
        r = whitened_residuals([every[n] for n in kept], X, loop_factor)
        # in the loops' own sigmas, or relative to their typical residual where the drift is larger than
        # the sigmas say (a systematic error leaves every loop above its own sigmas)
        gate = settings.residual_gate * max(1.0, float(r.quantile(0.5)) / MEDIAN_CHI_7)
        worst = float(r.max())
        if worst <= gate:
            break
        # drop the worst, and with it any loop nearly as far off (a wrong group pulls its neighbours)
        drop = {kept[n] for n in torch.nonzero(r >= max(gate, 0.5 * worst))[:, 0].tolist()}
        for n in drop:
            reasons[n] = "residual"
        kept = [n for n in kept if n not in drop]
        while kept:  # a loop supported only by dropped ones has lost its support
            index = torch.tensor(kept)
            alone = selection.supports[index][:, index].sum(1) < settings.min_support
            if not bool(alone.any()):
                break
            for n in index[alone].tolist():
                reasons[n] = "unsupported"
            kept = index[~alone].tolist()
        X, odometry_factor, loop_factor = solve_graph(X0, odometry, [every[n] for n in kept], **solve)
        rounds += 1
    residuals = whitened_residuals(every, X, loop_factor)
    stats.update(
        {
            "loops_accepted": len(kept),
            "overlap_sigma_factor": odometry_factor,
            "loop_sigma_factor": loop_factor,
            "gate_rounds": rounds,
        }
    )
    return ClosureResult(X, reasons, residuals, selection.correction, stats)


def loop_input(
    relative: Tensor,
    home_i: list[tuple[int, int]],
    home_j: list[tuple[int, int]],
    lengths: Tensor,
    home_poses_i: Tensor,
    home_poses_j: Tensor,
    weight: Tensor,
    travelled: tuple[Tensor, Tensor],
    X0: list[Tensor],
) -> LoopInput:
    """:class:`LoopInput` from loops ``relative`` ``(L, 4, 4)`` (camera ``j`` into camera ``i``, home-window
    units), the frames' (window, row) homes, the windows' ``lengths`` ``(K,)``, the frames' normalised
    poses in their home windows ``(L, 4, 4)`` and their chained distances ``travelled`` ``(L,)`` each."""
    a = torch.tensor([w for w, _ in home_i], dtype=torch.int64)
    b = torch.tensor([w for w, _ in home_j], dtype=torch.int64)
    rel = relative.clone()
    rel[:, :3, :3] *= (lengths[b] / lengths[a])[:, None, None]
    rel[:, :3, 3] /= lengths[a][:, None]
    nodes = torch.stack(X0)
    return LoopInput(
        Z=home_poses_i @ rel @ _sim_inverse(home_poses_j),
        a=a,
        b=b,
        row_a=torch.tensor([r for _, r in home_i], dtype=torch.int64),
        row_b=torch.tensor([r for _, r in home_j], dtype=torch.int64),
        weight=weight,
        relative=rel,
        camera_i=nodes[a] @ home_poses_i,
        camera_j=nodes[b] @ home_poses_j,
        travelled_i=travelled[0],
        travelled_j=travelled[1],
    )
