"""Least squares on the window graph with gtsam: a staged initial guess, then Levenberg-Marquardt.

**Initial guess.** Levenberg-Marquardt from the chained trajectory finds the nearest minimum, and
with a long drive that is often not the right one: after a stop, whose windows fix no scale, the
chain can be off by a factor of ten in scale, and a loop then pulls it into a fold (measured on
synthetic drives with stops: 118 m ATE from the chain, 6.2 m from the truth, same graph). The guess
is therefore built the way pose-graph initialisations are (Carlone et al., ICRA 2015), in three
problems that each have one minimum: rotations by chordal relaxation
(``gtsam.InitializePose3.computeOrientationsChordal``); log-scales (linear), which only weigh the
scale measurements; then translations given both (linear: ``t_b - t_a = s_a R_a t_Z``). Translations
and scales together are linear too, but biased: every translation residual vanishes as the scales
shrink towards 0, so that solve pulls the scales down (by a factor of three near the start of a
4,500-frame drive). LM on the full Sim(3) graph refines the guess, the loops' translations included.

**Solve.** Gaussian by default: wrong loops are removed before (by
:mod:`~gpa_adapt.inference.loop_selection`) and after (by their residual: see
:class:`~gpa_adapt.inference.PoseGraph`), so the loops that stay are trusted with the information
their sigmas say. A robust kernel (Huber, Cauchy) and variance-component rescaling (each edge
class's information scaled by its median whitened residual after a first solve, never up) are
options, kept for the ablation of ``benchmarks/posegraph.py --ablate``: with the edges' information
right they change nothing there (the whitened residuals sit at their expected level, so rescaling
never inflates and the kernel is rarely active) but take two to five times as long; where the
odometry's information is too high for its drift they hand the correction back to the odometry.

Why gtsam, not pypose (both measured on the KITTI 09 oracle of ``tests/test_inference_pose_graph.py``:
227 windows, 8 true and 1 wrong loop edges, the same edges, rejection and solve, on this 2-core
machine): the ATE is the same (10.7 m both) but gtsam's sparse solver takes a fraction of a second
where pypose's dense LM (a Jacobian by autograd over all 1,582 parameters, then a dense Cholesky)
takes 80 s, and its cost grows with the square of the number of windows (a 4,000-frame sequence has
~570). gtsam also ships the Sim(3) group (``Similarity3``; note its ``x -> s (R x + t)`` convention,
translated here), ``BetweenFactorSimilarity3`` and robust noise models, as a maintained binary wheel.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from gpa_adapt.inference.loop_selection import _sim_inverse, _sim_parts

__all__ = [
    "SOLVER_GROUPS",
    "SOLVER_INITS",
    "SOLVER_KERNELS",
    "GraphEdge",
    "initial_guess",
    "solve_graph",
    "whitened_residuals",
]

MEDIAN_CHI_7 = 2.5206
"""Median of the norm of a 7-dimensional standard normal vector (sqrt of chi-square's median)."""

SOLVER_KERNELS = ("none", "huber", "cauchy")
SOLVER_INITS = ("staged", "chain")
SOLVER_GROUPS = ("sim3", "se3")


@dataclass
class GraphEdge:
    """``X_a^{-1} X_b ≈ Z`` (``Z`` a ``(4, 4)`` Sim(3) matrix ``[sR | t]``) with ``sigmas`` ``(7,)`` in
    gtsam's tangent order (rotation 3, translation 3, log-scale)."""

    a: int
    b: int
    Z: Tensor
    sigmas: Tensor


def _gtsam_parts(M: Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotations ``(N, 3, 3)``, gtsam translations ``t / s`` ``(N, 3)`` and scales ``(N,)`` of ``M``."""
    s, R, t = _sim_parts(M)
    return R.numpy(), (t / s[:, None]).numpy(), s.numpy()


def _to_gtsam(M: Tensor) -> Any:
    import gtsam

    R, t, s = _gtsam_parts(M[None])
    return gtsam.Similarity3(gtsam.Rot3(R[0]), t[0], float(s[0]))


def _values(nodes: list[Tensor]) -> Any:
    """gtsam Values holding ``nodes`` (Sim(3) ``(4, 4)`` each) at keys 0..N-1."""
    import gtsam

    R, t, s = _gtsam_parts(torch.stack(nodes))
    values = gtsam.Values()
    for k in range(len(nodes)):
        values.insert(k, gtsam.Similarity3(gtsam.Rot3(R[k]), t[k], float(s[k])))
    return values


def _from_gtsam(values: Any, count: int) -> list[Tensor]:
    parts = [values.atSimilarity3(k) for k in range(count)]
    s = torch.tensor([p.scale() for p in parts], dtype=torch.float64)
    out = torch.eye(4, dtype=torch.float64).repeat(count, 1, 1)
    out[:, :3, :3] = s[:, None, None] * torch.from_numpy(np.stack([p.rotation().matrix() for p in parts]))
    out[:, :3, 3] = torch.from_numpy(np.stack([p.translation() for p in parts])) * s[:, None]
    return list(out)


def whitened_residuals(edges: list[GraphEdge], X: list[Tensor], inflation: float = 1.0) -> Tensor:
    """``(E,)`` norms of the edges' tangent-space residuals divided by their sigmas (times ``inflation``)."""
    import gtsam

    if not edges:
        return torch.zeros(0, dtype=torch.float64)
    nodes = torch.stack(X)
    a = torch.tensor([e.a for e in edges])
    b = torch.tensor([e.b for e in edges])
    Z = torch.stack([e.Z for e in edges])
    E = _sim_inverse(Z) @ _sim_inverse(nodes[a]) @ nodes[b]
    R, t, s = _gtsam_parts(E)
    xi = np.stack(
        [
            gtsam.Similarity3.Logmap(gtsam.Similarity3(gtsam.Rot3(R[n]), t[n], float(s[n])))
            for n in range(len(edges))
        ]
    )
    sigmas = torch.stack([e.sigmas for e in edges]) * inflation
    return (torch.from_numpy(xi) / sigmas).norm(dim=-1)


def _lm(graph: Any, initial: Any, max_iterations: int) -> Any:
    import gtsam

    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-7)
    params.setAbsoluteErrorTol(1e-10)
    return gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()


def initial_guess(X0: list[Tensor], edges: list[GraphEdge]) -> list[Tensor]:
    """Nodes ``(4, 4)`` Sim(3) from ``edges`` in three convex steps (module docstring); node 0: ``X0[0]``."""
    import gtsam

    n = len(X0)
    Z = torch.stack([e.Z for e in edges])
    sig = torch.stack([e.sigmas for e in edges]).numpy()
    a = [e.a for e in edges]
    b = [e.b for e in edges]
    s_z, R_z, t_z = _sim_parts(Z)
    R_np, s_log = R_z.numpy(), s_z.log().numpy()
    zero = np.zeros(3)
    # 1. rotations: chordal relaxation over the rotation parts (translations play no part)
    rotations = gtsam.NonlinearFactorGraph()
    for k in range(len(edges)):
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.concatenate([sig[k, :3], [1.0, 1.0, 1.0]]))
        rotations.add(gtsam.BetweenFactorPose3(a[k], b[k], gtsam.Pose3(gtsam.Rot3(R_np[k]), zero), noise))
    rotations.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)))
    chordal = gtsam.InitializePose3.computeOrientationsChordal(
        gtsam.InitializePose3.buildPose3graph(rotations)
    )
    R = torch.from_numpy(np.stack([chordal.atRot3(k).matrix() for k in range(n)]))
    s0, R0, t0 = _sim_parts(X0[0])
    R = R0 @ R[0].T @ R
    # 2. log-scales: linear
    scales = gtsam.NonlinearFactorGraph()
    scales.add(gtsam.PriorFactorDouble(0, float(s0.log()), gtsam.noiseModel.Isotropic.Sigma(1, 1e-9)))
    for k in range(len(edges)):
        noise = gtsam.noiseModel.Isotropic.Sigma(1, float(sig[k, 6]))
        scales.add(gtsam.BetweenFactorDouble(a[k], b[k], float(s_log[k]), noise))
    start = gtsam.Values()
    for k in range(n):
        start.insert(k, 0.0)
    solved = gtsam.GaussNewtonOptimizer(scales, start).optimize()
    s = torch.tensor([solved.atDouble(k) for k in range(n)], dtype=torch.float64).exp()
    # 3. translations given rotations and scales: t_b - t_a = s_a R_a t_Z, linear
    moves = (s[a, None] * (R[a] @ t_z[..., None])[..., 0]).numpy()
    trans_sigma = (torch.from_numpy(sig[:, 3]) * s[a]).numpy()
    positions = gtsam.NonlinearFactorGraph()
    positions.add(gtsam.PriorFactorPoint3(0, t0.numpy(), gtsam.noiseModel.Isotropic.Sigma(3, 1e-9)))
    for k in range(len(edges)):
        noise = gtsam.noiseModel.Isotropic.Sigma(3, float(trans_sigma[k]))
        positions.add(gtsam.BetweenFactorPoint3(a[k], b[k], moves[k], noise))
    start = gtsam.Values()
    for k in range(n):
        start.insert(k, zero)
    solved = gtsam.GaussNewtonOptimizer(positions, start).optimize()
    out = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    out[:, :3, :3] = s[:, None, None] * R
    out[:, :3, 3] = torch.from_numpy(np.stack([solved.atPoint3(k) for k in range(n)]))
    return list(out)


def _graph(X0: list[Tensor], edges: list[GraphEdge], factors: list[float], robust: list[Any]) -> Any:
    """Sim(3) factor graph: node 0 held at ``X0[0]``; edge ``k``'s sigmas times ``factors[k]``, its noise
    model wrapped in ``robust[k]`` (an m-estimator or None)."""
    import gtsam

    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorSimilarity3(0, _to_gtsam(X0[0]), gtsam.noiseModel.Isotropic.Sigma(7, 1e-9)))
    R, t, s = _gtsam_parts(torch.stack([e.Z for e in edges]))
    sig = torch.stack([e.sigmas for e in edges]).numpy()
    for k, edge in enumerate(edges):
        noise = gtsam.noiseModel.Diagonal.Sigmas(sig[k] * factors[k])
        if robust[k] is not None:
            noise = gtsam.noiseModel.Robust.Create(robust[k], noise)
        Z = gtsam.Similarity3(gtsam.Rot3(R[k]), t[k], float(s[k]))
        graph.add(gtsam.BetweenFactorSimilarity3(edge.a, edge.b, Z, noise))
    return graph


def _solve_rigid(
    X0: list[Tensor], edges: list[GraphEdge], start: list[Tensor], max_iterations: int
) -> list[Tensor]:
    """SE(3) graph with every node's scale held at ``start``'s: edge ``a -> b`` becomes the rigid motion
    ``(R_Z, s_a t_Z)`` in world units (translation sigmas times ``s_a``); returns Sim(3) nodes."""
    import gtsam

    nodes = torch.stack(start)
    s, R, t = _sim_parts(nodes)
    _, R_z, t_z = _sim_parts(torch.stack([e.Z for e in edges]))
    a = torch.tensor([e.a for e in edges])
    moves = (s[a, None] * t_z).numpy()
    sig = torch.stack([e.sigmas[:6] for e in edges])
    sig[:, 3:] *= s[a, None]
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(gtsam.Rot3(R[0].numpy()), t[0].numpy()),
                                     gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)))  # fmt: skip
    for k, edge in enumerate(edges):
        noise = gtsam.noiseModel.Diagonal.Sigmas(sig[k].numpy())
        graph.add(
            gtsam.BetweenFactorPose3(edge.a, edge.b, gtsam.Pose3(gtsam.Rot3(R_z[k].numpy()), moves[k]), noise)
        )
    initial = gtsam.Values()
    for k in range(len(start)):
        initial.insert(k, gtsam.Pose3(gtsam.Rot3(R[k].numpy()), t[k].numpy()))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-7)
    params.setAbsoluteErrorTol(1e-10)
    solved = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    out = nodes.clone()
    for k in range(len(start)):
        pose = solved.atPose3(k)
        out[k, :3, :3] = s[k] * torch.from_numpy(pose.rotation().matrix())
        out[k, :3, 3] = torch.from_numpy(pose.translation())
    return list(out)


def solve_graph(
    X0: list[Tensor],
    odometry: list[GraphEdge],
    loops: list[GraphEdge],
    *,
    group: str = "sim3",
    init: str = "staged",
    kernel: str = "none",
    width: float = 3.75,
    rescale: bool = False,
    max_iterations: int = 100,
) -> tuple[list[Tensor], float, float]:
    """Optimise nodes ``X0`` (``(4, 4)`` Sim(3) each, node 0 held fixed) from ``init`` (``"staged"``: see
    the module docstring; ``"chain"``: ``X0``), loop edges under ``kernel`` (``SOLVER_KERNELS``), after
    variance-component ``rescale`` when asked. ``group="se3"`` solves a rigid graph instead, every
    node's scale held where the initial guess puts it (Gaussian; kernel and rescaling do not apply).

    Returns the nodes and the sigma factors of the overlap and the loop edges (1 without ``rescale``).
    Without loops the chain of overlap edges is already optimal: ``X0``.
    """
    if not loops:
        return X0, 1.0, 1.0
    import gtsam

    edges = odometry + loops
    start = initial_guess(X0, edges) if init == "staged" else X0
    if group == "se3":
        return _solve_rigid(X0, edges, start, max_iterations), 1.0, 1.0
    initial = _values(start)
    estimator = {"huber": gtsam.noiseModel.mEstimator.Huber, "cauchy": gtsam.noiseModel.mEstimator.Cauchy}
    plain = [None] * len(edges)
    if not rescale and kernel == "none":
        return (
            _from_gtsam(_lm(_graph(X0, edges, [1.0] * len(edges), plain), initial, max_iterations), len(X0)),
            1.0,
            1.0,
        )
    first = _lm(_graph(X0, edges, [1.0] * len(edges), plain), initial, max_iterations)
    odometry_factor, loop_factor = 1.0, 1.0
    if rescale:
        X1 = _from_gtsam(first, len(X0))

        def factor(group: list[GraphEdge]) -> float:
            return max(1.0, float(whitened_residuals(group, X1).median()) / MEDIAN_CHI_7) if group else 1.0

        odometry_factor, loop_factor = factor(odometry), factor(loops)
    robust = plain[: len(odometry)] + [
        None if kernel == "none" else estimator[kernel].Create(width) for _ in loops
    ]
    factors = [odometry_factor] * len(odometry) + [loop_factor] * len(loops)
    solved = _lm(_graph(X0, edges, factors, robust), first, max_iterations)
    return _from_gtsam(solved, len(X0)), odometry_factor, loop_factor
