"""Loop detection and verification for long sequences (VGGT-Long's recipe, without downloads).

1. **Candidates** (:func:`loop_candidates`): per-frame global descriptors (GeM-pooled DINO patch tokens,
   :func:`~gpa_adapt.inference.adapters.gem_descriptors`) are centred on their sequence mean (this
   removes what every frame of a drive shares, sky and road, so unrelated frames score near 0) and
   compared by cosine similarity; for every frame the most similar earlier frame at least ``min_gap``
   frames back is a candidate when above ``threshold``, provided the camera *left* that place in
   between (some frame between the two is below ``threshold`` too: a car waiting at a light sees one
   place for many frames, which is no revisit); non-maximum suppression keeps the best pair in every
   ``nms`` x ``nms`` frame neighbourhood (VGGT-Long: 0.85 with SALAD, gap 10, NMS 25).
2. **Verification** (:class:`LoopVerifier`): the network runs on a *loop window* of frames around both
   sides (``half`` frames around each, re-read from the sequence: only descriptors and window poses are
   kept during prediction, never images). The confident pixels of frame ``i`` are back-projected with
   the loop window's depth, moved into frame ``j`` by its poses and compared with ``j``'s depth there
   (and the other way round); the loop is accepted when enough confident points agree. Its Sim(3)
   comes from that window: the relative pose of ``i`` and ``j``, with each camera's scale converted
   to its home window's units by the ratio of the frame's median depths.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from gpa_adapt.errors import ConfigError, DataError
from gpa_adapt.geometry.camera import backproject
from gpa_adapt.geometry.se3 import se3_inverse
from gpa_adapt.inference.pose_graph import PoseGraph
from gpa_adapt.inference.types import WindowPrediction

__all__ = ["LoopCandidate", "LoopCheck", "LoopClosure", "LoopVerifier", "loop_candidates"]


@dataclass(frozen=True)
class LoopClosure:
    """Settings of loop closure in :func:`~gpa_adapt.inference.predict_trajectory` (``loop_closure=``).

    ``threshold``, ``min_gap`` (frames; None: three windows, so a loop never joins overlapping or
    neighbouring windows), ``nms`` (frames; None: one window, so a revisit gives a loop every window
    and the pose graph's support test sees several) and ``max_candidates`` select candidates; ``half`` (None:
    half the window) frames around each side make the loop window; ``depth_tol`` (relative),
    ``min_agreement`` (fraction) and ``min_points`` decide verification; ``max_drift`` and
    ``min_support`` go to the :class:`~gpa_adapt.inference.PoseGraph` (its loop selection: relax
    ``max_drift`` towards 1 only for an odometry known to be far off, e.g. one that cannot turn).
    """

    threshold: float = 0.85
    min_gap: int | None = None
    nms: int | None = None
    max_candidates: int = 100
    half: int | None = None
    depth_tol: float = 0.05
    min_agreement: float = 0.3
    min_points: int = 100
    conf_quantile: float = 0.25
    max_drift: float = 0.5
    min_support: int = 2

    def __post_init__(self) -> None:
        if not -1.0 <= self.threshold <= 1.0:
            raise ConfigError(
                f"loop threshold must be a cosine similarity in [-1, 1], got {self.threshold!r}"
            )
        for name in ("max_candidates", "min_points"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ConfigError(f"loop {name} must be a positive integer, got {getattr(self, name)!r}")
        for name in ("min_gap", "half", "nms"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ConfigError(f"loop {name} must be a positive integer or None, got {value!r}")
        if not (self.depth_tol > 0 and 0 < self.min_agreement <= 1 and 0 <= self.conf_quantile < 1):
            raise ConfigError(
                "loop depth_tol must be > 0, min_agreement in (0, 1], conf_quantile in [0, 1);"
                f" got {self.depth_tol!r}, {self.min_agreement!r}, {self.conf_quantile!r}"
            )


@dataclass(frozen=True)
class LoopCandidate:
    """Frames ``i < j`` whose descriptors have cosine ``similarity``."""

    i: int
    j: int
    similarity: float


def loop_candidates(
    descriptors: Tensor,
    frame_ids: Sequence[int] | Tensor,
    *,
    threshold: float = 0.85,
    min_gap: int = 30,
    nms: int = 10,
    max_candidates: int = 100,
    block: int = 256,
) -> list[LoopCandidate]:
    """Loop candidates from descriptors ``(N, D)`` of frames ``frame_ids`` ``(N,)`` (module docstring).

    Returns at most ``max_candidates``, most similar first. Works on ``block`` x ``block`` tiles of
    float32 similarities, so beyond the descriptors themselves (kept in their own dtype, float16 in
    prediction) memory does not grow with ``N``.
    """
    ids = torch.as_tensor(frame_ids, dtype=torch.int64).reshape(-1)
    if descriptors.ndim != 2 or descriptors.shape[0] != ids.numel():
        raise DataError(f"loop descriptors must be (N={ids.numel()}, D), got {tuple(descriptors.shape)}")
    n = ids.numel()
    if n < 2:
        return []
    blocks = [slice(s, min(s + block, n)) for s in range(0, n, block)]
    mean = sum(descriptors[b].float().sum(0) for b in blocks) / n

    def unit(b: slice) -> Tensor:
        return F.normalize(descriptors[b].float() - mean, dim=-1)

    best_sim = torch.full((n,), -math.inf)
    best_idx = torch.full((n,), -1, dtype=torch.int64)
    for rows in blocks:
        a = unit(rows)
        for cols in blocks:
            allowed = ids[None, cols] <= ids[rows, None] - min_gap
            if not bool(allowed.any()):
                continue
            sim = (a @ unit(cols).T).masked_fill_(~allowed, -math.inf)
            value, index = sim.max(dim=1)
            better = value > best_sim[rows]
            best_sim[rows] = torch.where(better, value, best_sim[rows])
            best_idx[rows] = torch.where(better, index + cols.start, best_idx[rows])
    keep = torch.nonzero(best_sim >= threshold)[:, 0]
    order = keep[torch.argsort(best_sim[keep], descending=True, stable=True)]
    chosen: list[LoopCandidate] = []
    for n in order.tolist():
        i, j = int(ids[best_idx[n]]), int(ids[n])
        if any(abs(i - c.i) < nms and abs(j - c.j) < nms for c in chosen):
            continue
        if not _left_between(descriptors, mean, int(best_idx[n]), n, threshold, block):
            continue
        chosen.append(LoopCandidate(i, j, float(best_sim[n])))
        if len(chosen) >= max_candidates:
            break
    return chosen


def _left_between(descriptors: Tensor, mean: Tensor, a: int, b: int, threshold: float, block: int) -> bool:
    """Whether some frame between rows ``a < b`` is less similar than ``threshold`` to row ``a``."""
    anchor = F.normalize(descriptors[a].float() - mean, dim=-1)
    for start in range(a + 1, b, block):
        rows = descriptors[start : min(start + block, b)].float() - mean
        if bool((F.normalize(rows, dim=-1) @ anchor < threshold).any()):
            return True
    return False


@dataclass
class LoopCheck:
    """The verdict on one candidate: ``accepted``, ``agreement`` (fraction), agreeing ``points``, the
    loop's ``relative`` Sim(3) ``(4, 4)`` (camera ``j`` into camera ``i``, home-window units) and its
    ``weight`` for :meth:`PoseGraph.add_loop` (the fraction of the two frames' pixels that agree: a loop
    window is one network prediction like any window, so a loop whose two views agree everywhere is as
    reliable as a typical overlap, and one verified by few points, little overlap or a low agreement,
    is worth less), or why it was refused (``reason``)."""

    candidate: LoopCandidate
    accepted: bool
    agreement: float
    points: int
    relative: Tensor | None = None
    weight: float = 1.0
    reason: str = ""


def _agreement(
    pred: WindowPrediction, K: Tensor, a: int, b: int, conf_quantile: float, depth_tol: float
) -> Tensor:
    """``(P,)`` bool over the confident pixels of frame ``a`` (loop-window row): does frame ``b`` see
    the point, confidently, at the depth it should have (within ``depth_tol``, relative)?"""
    depth, conf = pred.depth.double(), None if pred.conf is None else pred.conf.double()
    poses = pred.poses.double()
    H, W = depth.shape[-2:]

    def confident(row: int) -> Tensor:
        d = depth[row]
        mask = (d > 0) & torch.isfinite(d)
        if conf is not None and mask.any():
            c = conf[row]
            mask &= c >= torch.quantile(c[mask].float(), conf_quantile).to(c.dtype)
        return mask

    mask_a, mask_b = confident(a), confident(b)
    points = backproject(depth[a], K[a])[mask_a]  # (P, 3) in camera a
    T = se3_inverse(poses[b]) @ poses[a]  # camera a -> camera b
    in_b = points @ T[:3, :3].T + T[:3, 3]
    z = in_b[:, 2]
    uvw = in_b @ K[b].T
    u = torch.round(uvw[:, 0] / uvw[:, 2].clamp_min(1e-12)).long()
    v = torch.round(uvw[:, 1] / uvw[:, 2].clamp_min(1e-12)).long()
    inside = (z > 1e-9) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    u, v = u.clamp(0, W - 1), v.clamp(0, H - 1)
    d_b = depth[b][v, u]
    error = (z - d_b).abs() / d_b.clamp_min(1e-12)
    return inside & mask_b[v, u] & (error <= depth_tol)


class LoopVerifier:
    """Verifies loop candidates by running the network on loop windows (see the module docstring).

    Args:
        predictor: ``(images (S, 3, H, W), K (3, 3) or None) -> WindowPrediction``.
        read_frames: ``frame ids -> (images (S, 3, H, W), K (3, 3))`` at the network's input size.
        graph: the pose graph holding every frame (for home-window poses and depth scales).
        settings: :class:`LoopClosure`; ``half`` must be set.
        known_intrinsics: pass K to the predictor (as prediction does).
    """

    def __init__(
        self,
        predictor: Callable[[Tensor, Tensor | None], WindowPrediction],
        read_frames: Callable[[list[int]], tuple[Tensor, Tensor]],
        graph: PoseGraph,
        settings: LoopClosure,
        *,
        known_intrinsics: bool = True,
    ) -> None:
        if settings.half is None:
            raise ConfigError("LoopVerifier needs LoopClosure.half (frames around each side)")
        self.predictor, self.read_frames, self.graph, self.settings = predictor, read_frames, graph, settings
        self.known_intrinsics = known_intrinsics
        self._frames = graph.frame_ids.tolist()
        self._position = {f: n for n, f in enumerate(self._frames)}

    def _side(self, frame: int) -> list[int]:
        half, n = self.settings.half, len(self._frames)
        start = min(max(self._position[frame] - half // 2, 0), max(n - half, 0))
        return self._frames[start : start + half]

    def loop_window(self, candidate: LoopCandidate) -> list[int]:
        """Frame ids of the loop window: ``half`` frames around ``i``, then ``half`` around ``j``."""
        side_i, side_j = self._side(candidate.i), self._side(candidate.j)
        return side_i + [f for f in side_j if f not in side_i]

    def verify(self, candidate: LoopCandidate) -> LoopCheck:
        s = self.settings
        ids = self.loop_window(candidate)
        images, K = self.read_frames(ids)
        pred = self.predictor(images, K if self.known_intrinsics else None)
        if not isinstance(pred, WindowPrediction):
            raise DataError(f"the model returned {type(pred).__name__}; expected a WindowPrediction")
        pred.validate(len(ids))
        Kw = (pred.intrinsics if pred.intrinsics is not None else K).detach().double().cpu()
        Kw = Kw.expand(len(ids), 3, 3) if Kw.ndim == 2 else Kw
        a, b = ids.index(candidate.i), ids.index(candidate.j)
        forward = _agreement(pred, Kw, a, b, s.conf_quantile, s.depth_tol)
        backward = _agreement(pred, Kw, b, a, s.conf_quantile, s.depth_tol)
        agreement = min(
            float(forward.float().mean()) if forward.numel() else 0.0,
            float(backward.float().mean()) if backward.numel() else 0.0,
        )
        points = int(forward.sum() + backward.sum())
        if agreement < s.min_agreement or points < s.min_points:
            return LoopCheck(candidate, False, agreement, points, reason="few points agree")
        scale_i, scale_j = self.graph.depth_scale(candidate.i), self.graph.depth_scale(candidate.j)
        if scale_i is None or scale_j is None:
            return LoopCheck(candidate, False, agreement, points, reason="no depth in the home windows")
        depth = pred.depth.double()
        d_i, d_j = depth[a][depth[a] > 0].median(), depth[b][depth[b] > 0].median()
        to_i, to_j = scale_i / float(d_i), scale_j / float(d_j)  # loop-window units -> home-window units
        poses = pred.poses.double().cpu()
        T = se3_inverse(poses[a]) @ poses[b]  # camera j -> camera i, loop-window units
        relative = torch.eye(4, dtype=torch.float64)
        relative[:3, :3] = T[:3, :3] * (to_i / to_j)
        relative[:3, 3] = T[:3, 3] * to_i
        pixels = 2 * depth.shape[-1] * depth.shape[-2]
        return LoopCheck(candidate, True, agreement, points, relative, min(1.0, points / pixels), "verified")
