"""A Sim(3) pose graph over windows: overlap fusion and loop closure for long sequences.

Nodes are windows: ``X_k`` maps window ``k``'s coordinates into the world (window 0's frame). Overlap
edges tie consecutive windows through their shared frames (with depth: the chainer's robust Sim(3),
:func:`~gpa_adapt.inference.chaining.fit_overlap`; without: the shared frames' poses, at least two,
:func:`~gpa_adapt.inference.chaining.fit_overlap_poses`). Their sigmas come from a per-step noise
model pooled over the sequence (:mod:`gpa_adapt.inference.graph_information`): an edge is as
uncertain as the walk from each window's first frame to the shared frames, and its scale as the way
it was fixed (camera centres that barely move fix none). Loop edges (:meth:`PoseGraph.add_loop`) join
the two frames' home windows (the first window holding each frame) and carry those windows' walks
to the frames plus a typical overlap edge's error over ``weight``.

:meth:`PoseGraph.optimize` (:mod:`gpa_adapt.inference.graph_closure`) (1) rejects wrong loops on the
odometry-only (chained) solution by a drift test, pairwise consistency, support and conflicts
(:mod:`gpa_adapt.inference.loop_selection`), (2) solves the graph with gtsam from a staged initial
guess, Gaussian (:mod:`gpa_adapt.inference.graph_solver`, which also says why gtsam), (3) drops
loops the solved graph cannot fit and solves again, (4) fuses the overlap: a frame held by several
windows gets the chordal mean of their rotations and the mean of their positions, re-anchored so that
the first frame is the world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from gpa_adapt.errors import ConfigError, DataError
from gpa_adapt.geometry.se3 import orthonormalize_rotation
from gpa_adapt.geometry.sim3 import Similarity
from gpa_adapt.inference.chaining import CHAIN_ALIGNS, WindowGeometry, fit_overlap, fit_overlap_poses
from gpa_adapt.inference.graph_closure import GraphSettings, close_loops, loop_input
from gpa_adapt.inference.graph_information import EDGE_RECORD, edge_record
from gpa_adapt.inference.graph_solver import SOLVER_KERNELS
from gpa_adapt.inference.loop_selection import _sim_parts
from gpa_adapt.inference.store import RowStore
from gpa_adapt.inference.types import LoopEdge
from gpa_adapt.threads import single_threaded

__all__ = ["LOOP_KERNELS", "PoseGraph"]

LOOP_KERNELS = SOLVER_KERNELS


@dataclass
class _Node:
    frame_ids: list[int]
    offset: int  # its first row in PoseGraph._poses: (S, 4, 4) float64, translations divided by length
    length: float  # the window's unit: its median depth, or its camera spread without depth


def _frame_medians(depth: Tensor) -> list[float | None]:
    """Median valid depth of every frame of ``depth`` ``(S, H, W)`` (None where no pixel is valid)."""
    valid = (depth > 0) & torch.isfinite(depth)
    d = torch.where(valid, depth, torch.nan).reshape(depth.shape[0], -1)
    return [None if math.isnan(m) else m for m in d.nanmedian(dim=1).values.tolist()]


def _rescale(M: Tensor, into: float, out_of: float) -> Tensor:
    """``M`` re-expressed with input coordinates divided by ``out_of`` and output divided by ``into``."""
    N = M.clone()
    N[:3, :3] *= out_of / into
    N[:3, 3] /= into
    return N


class PoseGraph:
    """Windows of a sequence (and loops between its frames) -> one camera-to-world trajectory.

    Args:
        align: how consecutive windows with depth are fitted (see
            :mod:`gpa_adapt.inference.chaining`; ``"sim3"`` default).
        information: edge sigmas, ``"walk"`` (default: the per-step noise model of
            :mod:`~gpa_adapt.inference.graph_information`) or ``"residual"`` (each fit's own residual).
        group: ``"sim3"`` (default) or ``"se3"`` (a rigid graph, every window's scale held where the
            initial guess puts it; for comparison).
        init: ``"staged"`` (default: rotations, scales, then translations, each convex) or ``"chain"``
            (Levenberg-Marquardt from the chained trajectory) (:mod:`~gpa_adapt.inference.graph_solver`).
        loop_kernel: ``"none"`` (default: Gaussian loop edges), ``"huber"`` or ``"cauchy"``, with threshold
            ``kernel_width`` on an edge's whitened 7-vector norm.
        rescale: variance-component rescaling of both edge classes before a second solve.
        tolerance, max_drift, min_support, support_radius: loop selection
            (:mod:`gpa_adapt.inference.loop_selection`): pairwise consistency within ``tolerance`` of the
            distance between loop ends, support by ``min_support`` consistent loops (itself included)
            within ``support_radius`` windows (``1`` accepts lone loops), and a correction of at most
            ``max_drift`` of the distance travelled (None: no drift test).
        residual_gate: after the solve, loops whose whitened residual exceeds this are dropped and the
            graph solved again (None: keep every selected loop) (:mod:`~gpa_adapt.inference.graph_closure`).
        min_sigma: floor of every sigma (a perfect fit would otherwise get infinite weight).
        conf_quantile, max_points, min_points, irls_iters: passed to the depth fit.
        max_iterations: Levenberg-Marquardt iterations per solve.
    """

    def __init__(
        self,
        align: str = "sim3",
        *,
        information: str = "walk",
        group: str = "sim3",
        init: str = "staged",
        loop_kernel: str = "none",
        kernel_width: float = 3.75,
        rescale: bool = False,
        tolerance: float = 0.2,
        max_drift: float | None = 0.5,
        min_support: int = 2,
        support_radius: float = 8.0,
        residual_gate: float | None = 5.0,
        min_sigma: float = 1e-3,
        conf_quantile: float = 0.25,
        max_points: int = 50_000,
        min_points: int = 50,
        irls_iters: int = 3,
        max_iterations: int = 100,
    ) -> None:
        if align not in CHAIN_ALIGNS:
            raise ConfigError(f"PoseGraph align must be one of {CHAIN_ALIGNS}, got {align!r}")
        self.align = align
        self.settings = GraphSettings(
            information=information,
            group=group,
            init=init,
            loop_kernel=loop_kernel,
            kernel_width=kernel_width,
            rescale=rescale,
            tolerance=tolerance,
            max_drift=max_drift,
            min_support=min_support,
            support_radius=support_radius,
            residual_gate=residual_gate,
            min_sigma=min_sigma,
            max_iterations=max_iterations,
        )
        self.fit_options = {
            "conf_quantile": conf_quantile,
            "max_points": max_points,
            "min_points": min_points,
            "irls_iters": irls_iters,
        }
        self._nodes: list[_Node] = []
        # long-lived per-window state lives in chunked stores (see gpa_adapt.inference.store)
        self._poses, self._edge_Z, self._edge_sigmas = RowStore((4, 4)), RowStore((4, 4)), RowStore((7,))
        self._edge_records = RowStore((EDGE_RECORD,))
        self._home: dict[int, tuple[int, int]] = {}
        self._rows: list[tuple[int, int, int]] = []  # (frame, window, row) for every frame of every window
        self._prev: WindowGeometry | None = None
        self._depth_scale: dict[int, float] = {}
        self.loops: list[LoopEdge] = []
        self._to_world: tuple[Tensor, Tensor, Tensor] | None = None
        self.stats: dict[str, Any] = {}

    # ------------------------------------------------------------------ building

    @property
    def num_windows(self) -> int:
        return len(self._nodes)

    @property
    def frame_ids(self) -> Tensor:
        """``(N,)`` int64: every frame held by some window, increasing (the rows of :meth:`optimize`)."""
        return torch.tensor(sorted(self._home), dtype=torch.int64)

    def home_window(self, frame: int) -> int:
        """Index of the first window that holds ``frame`` (its units are the frame's units in loops)."""
        if frame not in self._home:
            raise DataError(f"frame {frame} is in no window of the pose graph")
        return self._home[frame][0]

    def depth_scale(self, frame: int) -> float | None:
        """Median valid depth of ``frame`` in its home window's units, or None for pose-only windows."""
        return self._depth_scale.get(frame)

    def add_window(
        self,
        frame_ids: Any,
        poses: Tensor,
        depth: Tensor | None = None,
        conf: Tensor | None = None,
        intrinsics: Tensor | None = None,
    ) -> int:
        """Add the next window; returns its index.

        ``frame_ids`` ``(S,)``; ``poses`` ``(S, 4, 4)`` camera-to-window, any scale; ``depth`` ``(S, H, W)``
        in the poses' scale with ``conf`` ``(S, H, W)`` and ``intrinsics`` ``(3, 3)`` / ``(S, 3, 3)``, or
        None to tie this window to the previous one by the shared frames' poses alone (>= 2 shared).
        Only the latest window's depth is kept (for the next overlap), so memory grows by the poses alone.
        """
        ids = [int(f) for f in (frame_ids.tolist() if isinstance(frame_ids, Tensor) else frame_ids)]
        S = len(ids)
        if S < 1 or len(set(ids)) != S:
            raise DataError(f"window frame_ids must be distinct frame indices, got {ids}")
        if not isinstance(poses, Tensor) or poses.shape != (S, 4, 4) or not bool(torch.isfinite(poses).all()):
            raise DataError(
                f"window poses must be a finite (S={S}, 4, 4) tensor, got "
                f"{tuple(poses.shape) if isinstance(poses, Tensor) else type(poses).__name__}"
            )
        if depth is not None and (depth.ndim != 3 or depth.shape[0] != S):
            raise DataError(f"window depth must be (S={S}, H, W), got {tuple(depth.shape)}")
        if conf is not None and (depth is None or conf.shape != depth.shape):
            raise DataError("window conf must come with depth and match its shape")
        if depth is not None and intrinsics is None:
            raise DataError("a window with depth needs intrinsics (3, 3) or (S, 3, 3)")
        current = WindowGeometry(ids, poses, depth, conf, intrinsics)
        k = len(self._nodes)
        label = f"window {k}"
        if self._prev is not None:
            shared = [f for f in ids if f in self._prev.index]
            if not shared:
                raise DataError(
                    f"{label} (frames {ids[0]}..{ids[-1]}) shares no frame with the previous window;"
                    " consecutive windows must overlap"
                )
            if self._prev.depth is not None and current.depth is not None:
                fit = fit_overlap(self._prev, current, self.align, label=label, **self.fit_options)
            else:
                fit = fit_overlap_poses(self._prev, current, label=label)
        medians = _frame_medians(current.depth) if current.depth is not None else []
        length = self._window_length(current, medians)
        if self._prev is not None:
            prev_length = self._nodes[-1].length
            Z = _rescale(fit.transform.matrix(), prev_length, length)
            root_n = math.sqrt(fit.frames)
            floor = self.settings.min_sigma
            rot = max(fit.rot_rms, floor) / root_n
            rel = max(fit.rms / prev_length, floor) / root_n
            scale_sigma = rel if fit.scale_fitted else 1.0  # a scale set to 1 says nothing about scale
            self._edge_Z.append(Z)
            self._edge_sigmas.append(torch.tensor([rot] * 3 + [rel] * 3 + [scale_sigma], dtype=torch.float64))
            prev_rows = [self._prev.index[f] for f in shared]
            cur_rows = [current.index[f] for f in shared]
            record = edge_record(
                fit.rot_rms,
                fit.centre_rms / prev_length,
                fit.rms / prev_length,
                fit.scale_from if fit.scale_fitted else "none",
                prev_rows,
                cur_rows,
                self._prev.poses[prev_rows, :3, 3] / prev_length,
                current.poses[cur_rows, :3, 3] / length,
            )
            self._edge_records.append(record)
        normalised = current.poses.clone()
        normalised[:, :3, 3] /= length
        self._nodes.append(_Node(ids, self._poses.append(normalised), length))
        for row, f in enumerate(ids):
            if f not in self._home:
                self._home[f] = (k, row)
                if medians and medians[row] is not None:
                    self._depth_scale[f] = medians[row]
            self._rows.append((f, k, row))
        # keep depth only for the next overlap fit
        self._prev = current
        self._to_world = None
        return k

    @staticmethod
    def _window_length(window: WindowGeometry, medians: list[float | None]) -> float:
        """The window's unit: the median of its frames' median depths, else its camera spread."""
        valid = [m for m in medians if m is not None]
        if valid:
            return float(torch.tensor(valid).median())
        centres = window.poses[:, :3, 3]
        spread = float((centres - centres.mean(0)).square().sum(-1).mean().sqrt())
        return spread if spread > 0 else 1.0

    def add_loop(self, i: int, j: int, relative: Tensor, weight: float = 1.0) -> int:
        """Add a loop between frames ``i`` and ``j``; returns its index in :attr:`loops`.

        ``relative`` ``(4, 4)``: the Sim(3) ``[s R | t]`` mapping camera-``j`` points into camera ``i``,
        each camera in its home window's units (:meth:`home_window`); ``weight``
        scales the information (1 = as reliable as a typical window overlap).
        """
        i, j = int(i), int(j)
        for f in (i, j):
            if f not in self._home:
                raise DataError(f"loop ({i}, {j}): frame {f} is in no window of the pose graph")
        if (
            not isinstance(relative, Tensor)
            or relative.shape != (4, 4)
            or not bool(torch.isfinite(relative).all())
        ):
            raise DataError(f"loop ({i}, {j}): relative must be a finite (4, 4) Sim(3) matrix")
        relative = relative.detach().to("cpu", torch.float64)
        s, R, _ = _sim_parts(relative)
        if not (s > 0 and torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-4)):
            raise DataError(
                f"loop ({i}, {j}): relative is not a similarity [s R | t] with s > 0, R a rotation"
            )
        if not (isinstance(weight, int | float) and math.isfinite(weight) and weight > 0):
            raise DataError(f"loop ({i}, {j}): weight must be a positive number, got {weight!r}")
        if self.home_window(i) == self.home_window(j):
            raise DataError(
                f"loop ({i}, {j}): both frames belong to window {self.home_window(i)};"
                " a loop joins two windows"
            )
        self.loops.append(LoopEdge(i, j, relative, float(weight)))
        self._to_world = None
        return len(self.loops) - 1

    # ------------------------------------------------------------------ solving

    def _chain(self) -> list[Tensor]:
        X = [torch.eye(4, dtype=torch.float64)]
        for Z in self._edge_Z.all():
            X.append(X[-1] @ Z)
        return X

    def _home_poses(self, frames: list[int]) -> Tensor:
        """``(F, 4, 4)`` normalised poses of ``frames`` in their home windows."""
        rows = [self._nodes[k].offset + row for k, row in (self._home[f] for f in frames)]
        return self._poses.take(torch.tensor(rows, dtype=torch.int64))

    def optimize(self) -> Tensor:
        """Solve the graph; returns ``(N, 4, 4)`` float64 SE(3) camera-to-world poses of :attr:`frame_ids`.

        The world is the camera of the first frame, in the units of the first window's poses. Each loop's
        verdict lands in :attr:`loops` (``accepted``, ``reason``, ``residual``, ``correction``) and the
        solve's numbers in :attr:`stats`.
        """
        if not self._nodes:
            raise DataError("the pose graph has no windows; add_window() first")
        with single_threaded():  # per-window and per-loop tensors: small ops
            return self._optimize()

    def _optimize(self) -> Tensor:
        X0 = self._chain()
        order = sorted(self._home)
        where = {f: n for n, f in enumerate(order)}
        nodes = torch.stack(X0)
        pos = (nodes[[self._home[f][0] for f in order]] @ self._home_poses(order))[:, :3, 3]
        travelled = torch.cat([pos.new_zeros(1), (pos[1:] - pos[:-1]).norm(dim=-1).cumsum(0)])
        firsts = torch.tensor([where[n.frame_ids[0]] for n in self._nodes])
        lasts = torch.tensor([where[n.frame_ids[-1]] for n in self._nodes])
        window_path = float((travelled[lasts] - travelled[firsts]).median())
        loops = None
        if self.loops:
            loops = loop_input(
                torch.stack([lp.relative for lp in self.loops]),
                [self._home[lp.i] for lp in self.loops],
                [self._home[lp.j] for lp in self.loops],
                torch.tensor([n.length for n in self._nodes], dtype=torch.float64),
                self._home_poses([lp.i for lp in self.loops]),
                self._home_poses([lp.j for lp in self.loops]),
                torch.tensor([lp.weight for lp in self.loops], dtype=torch.float64),
                (
                    travelled[torch.tensor([where[lp.i] for lp in self.loops])],
                    travelled[torch.tensor([where[lp.j] for lp in self.loops])],
                ),
                X0,
            )
        edges = (self._edge_Z.all(), self._edge_sigmas.all(), self._edge_records.all())
        result = close_loops(X0, *edges, loops, window_path, self.settings, self._nodes[0].length)
        for n, loop in enumerate(self.loops):
            loop.reason = result.reasons[n]
            loop.accepted = loop.reason == "accepted"
            loop.residual = float(result.residuals[n])
            loop.correction = float(result.corrections[n])
        self.stats = result.stats
        return self._fuse(result.nodes)

    def _fuse(self, X: list[Tensor]) -> Tensor:
        """Average each frame over the windows holding it; anchor on the first frame; window-0 units."""
        frames = sorted(self._home)
        where = {f: n for n, f in enumerate(frames)}
        slot = torch.tensor([where[f] for f, _, _ in self._rows])
        rows = torch.tensor([self._nodes[k].offset + row for _, k, row in self._rows], dtype=torch.int64)
        M = torch.stack([X[k] for _, k, _ in self._rows]) @ self._poses.take(rows)
        _, R, t = _sim_parts(M)
        count = torch.zeros(len(frames), dtype=torch.float64).index_add_(
            0, slot, torch.ones(len(slot), dtype=torch.float64)
        )
        rotations = torch.zeros(len(frames), 3, 3, dtype=torch.float64).index_add_(0, slot, R)
        positions = torch.zeros(len(frames), 3, dtype=torch.float64).index_add_(0, slot, t) / count[:, None]
        first = where[self._nodes[0].frame_ids[0]]
        R_all = orthonormalize_rotation(rotations)
        R0, t0 = R_all[first], positions[first]
        unit = self._nodes[0].length
        out = torch.eye(4, dtype=torch.float64).repeat(len(frames), 1, 1)
        out[:, :3, :3] = R0.T @ R_all
        out[:, :3, 3] = ((positions - t0) @ R0) * unit
        out[first] = torch.eye(4, dtype=torch.float64)
        # window k's own coordinates -> output world: the anchor (x -> unit R0^T (x - t0)) after X_k,
        # after dividing by the window's length; kept as (s, R, t) rows, a Similarity on request
        s, R, t = _sim_parts(torch.stack(X))
        lengths = torch.tensor([node.length for node in self._nodes], dtype=torch.float64)
        self._to_world = (unit * s / lengths, R0.T @ R, ((t - t0) @ R0) * unit)
        return out

    def window_to_world(self, k: int) -> Similarity:
        """After :meth:`optimize`: the similarity from window ``k``'s own coordinates to the output world."""
        if self._to_world is None:
            raise DataError("window_to_world() needs optimize() first (and again after adding to the graph)")
        s, R, t = self._to_world
        return Similarity(s[k], R[k], t[k])
