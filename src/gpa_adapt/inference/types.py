"""What a model returns for one window, and the chained result for a whole sequence."""

from __future__ import annotations

import math
from dataclasses import dataclass

from torch import Tensor

from gpa_adapt.errors import DataError

__all__ = ["ChainedFrame", "LoopEdge", "LoopRecord", "TrajectoryPrediction", "WindowPrediction"]


@dataclass
class WindowPrediction:
    """One window's prediction, in the window's own (arbitrary, per-window) scale.

    Attributes:
        poses: ``(S, 4, 4)`` camera-to-world relative to the window's frame 0 (``poses[0]`` = identity).
        depth: ``(S, H, W)`` z-depth, 0 where invalid.
        conf: ``(S, H, W)`` confidence (higher is better) or None.
        intrinsics: ``(3, 3)`` or ``(S, 3, 3)`` in pixels of the network input, or None to use the
            window's (known) intrinsics.
        descriptors: ``(S, D)`` one global image descriptor per frame (for loop detection), or None;
            filled from the backbone's patch tokens by :func:`~gpa_adapt.inference.as_window_predictor`
            when loop closure asks for them.
    """

    poses: Tensor
    depth: Tensor
    conf: Tensor | None = None
    intrinsics: Tensor | None = None
    descriptors: Tensor | None = None

    def validate(self, num_frames: int | None = None) -> None:
        """Raise :class:`DataError` when shapes disagree with each other or with ``num_frames``."""
        S = self.poses.shape[0]
        if self.poses.shape != (S, 4, 4):
            raise DataError(f"WindowPrediction.poses must be (S, 4, 4), got {tuple(self.poses.shape)}")
        if num_frames is not None and num_frames != S:
            raise DataError(f"WindowPrediction has {S} poses for a window of {num_frames} frames")
        if self.depth.ndim != 3 or self.depth.shape[0] != S:
            raise DataError(f"WindowPrediction.depth must be (S={S}, H, W), got {tuple(self.depth.shape)}")
        if self.conf is not None and self.conf.shape != self.depth.shape:
            raise DataError(
                f"WindowPrediction.conf {tuple(self.conf.shape)} must match depth {tuple(self.depth.shape)}"
            )
        if self.intrinsics is not None and self.intrinsics.shape not in ((3, 3), (S, 3, 3)):
            raise DataError(
                f"WindowPrediction.intrinsics must be (3, 3) or (S={S}, 3, 3),"
                f" got {tuple(self.intrinsics.shape)}"
            )
        if self.descriptors is not None and (self.descriptors.ndim != 2 or self.descriptors.shape[0] != S):
            raise DataError(
                f"WindowPrediction.descriptors must be (S={S}, D), got {tuple(self.descriptors.shape)}"
            )


@dataclass
class ChainedFrame:
    """One frame placed in the chained world frame (emitted once, by the first window holding it).

    ``pose`` ``(4, 4)`` float64 camera-to-world; ``depth`` ``(H, W)`` and ``conf`` in the chained (world)
    scale; ``intrinsics`` ``(3, 3)``; ``window`` the index of the window that placed it; ``scale`` the
    factor that window's depth and translations were multiplied by.
    """

    frame_id: int
    pose: Tensor
    depth: Tensor
    conf: Tensor | None
    intrinsics: Tensor
    window: int
    scale: float


@dataclass
class LoopEdge:
    """A loop constraint of a :class:`~gpa_adapt.inference.PoseGraph` and what the graph made of it.

    ``relative``: ``(4, 4)`` Sim(3) ``[s R | t]`` mapping camera-``j`` points into camera ``i``, each
    camera in the units of its home window (the first window added that holds the frame). After
    ``optimize()``: ``accepted``; ``reason``: ``"accepted"``, ``"drift"`` (asks for more correction than
    ``max_drift`` and the odometry's uncertainty allow), ``"unsupported"`` (no consistent loop nearby),
    ``"inconsistent"`` (disagrees with nearby loops that others agree with) or ``"residual"`` (the
    solved graph could not fit it); ``residual``: whitened residual norm in the optimised graph (its
    own sigmas); ``correction``: how far it would move frame ``j`` from the chained estimate, as a
    fraction of the distance travelled between the frames.
    """

    i: int
    j: int
    relative: Tensor
    weight: float = 1.0
    accepted: bool | None = None
    reason: str = ""
    residual: float = math.nan
    correction: float = math.nan


@dataclass
class LoopRecord:
    """One loop candidate and what became of it (a row of ``loops.txt``).

    ``similarity``: cosine similarity of the two frames' descriptors; ``agreement``: fraction of the
    confident points of either frame that the other frame's depth confirms in the loop window (NaN when
    not verified); ``accepted``: verified and kept by the pose graph; ``residual``: whitened residual of
    its edge in the optimised graph (NaN when it never became an edge); ``reason``: ``"accepted"`` or why
    not (``"few points agree"``, ``"drift"``, ``"unsupported"``, ``"inconsistent"``, ...).
    """

    i: int
    j: int
    similarity: float
    agreement: float = math.nan
    accepted: bool = False
    residual: float = math.nan
    reason: str = ""


@dataclass
class TrajectoryPrediction:
    """A chained trajectory (torch tensors, CPU).

    Attributes:
        frame_ids: ``(N,)`` int64 sequence frame indices, increasing.
        poses: ``(N, 4, 4)`` float64 camera-to-world, in the scale of the first window.
        timestamps: ``(N,)`` float64 seconds.
        window: ``(N,)`` int64 index of the window that placed each frame (for per-window colouring).
        scales: ``(W,)`` float64 scale factor applied to each window.
        gt_poses: ``(N, 4, 4)`` float64 ground truth of the same frames, or None.
        depths: list of ``(H, W)`` world-scale depth maps, only when asked for (``keep_depth``).
        loops: the loop candidates considered (``loop_closure=True``), else None.
    """

    frame_ids: Tensor
    poses: Tensor
    timestamps: Tensor
    window: Tensor
    scales: Tensor
    gt_poses: Tensor | None = None
    depths: list[Tensor] | None = None
    loops: list[LoopRecord] | None = None

    def __len__(self) -> int:
        return int(self.poses.shape[0])
