"""Noisy window predictions and loop edges made from ground-truth poses (for pose-graph tests).

Noise model of one window (frames ``f_0 .. f_{S-1}``), drawn independently for every window, so a
frame shared by two windows gets two different estimates:

- every GT step ``T_t = inv(G_{t-1}) G_t`` is perturbed on the right by ``exp(w_t)`` with
  ``w_t ~ N(0, rot_deg^2)`` per axis (radians after conversion) plus a systematic yaw bias of
  ``bias_deg`` about the camera's y axis (KITTI and OpenCV: y points down, so this is heading), and its
  translation by ``N(0, trans^2)`` metres per axis;
- the steps are composed from the identity (window poses relative to the window's first frame) and
  every translation is multiplied by one unknown scale per window, log-uniform in ``[0.2, 5]``.

Loop edges (true revisits): for every ``every``-th frame ``j``, the earlier frame ``i`` (more than
``gap`` frames before) closest to it, when closer than ``radius`` metres; the GT relative pose is
perturbed by ``loop_rot_deg`` / ``loop_trans`` and expressed in the units of the frames' home windows
(the first window holding each frame), which is the :meth:`PoseGraph.add_loop` convention.
Wrong loops join two frames more than ``wrong_min`` metres apart (and more than ``gap`` frames) and
claim they are a few metres apart with a small rotation, as a place-recognition mistake would.

:func:`oracle_case` puts it together for any ground truth: a KITTI-format pose file
(:func:`read_poses`) or a synthetic drive; :func:`city_drive` drives a seeded random route on a
street grid (revisits in both directions, turns, speed changes, optional stops), the long drives with
revisits that only one real sequence (KITTI 09) gives the tests here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gpa_adapt.geometry.se3 import make_se3, se3_inverse, so3_exp

KITTI_09 = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti-metrics-09" / "gt_09.txt"


def window_ids(n: int, size: int, overlap: int) -> list[list[int]]:
    """Frame ids of windows of ``size`` frames, ``overlap`` shared, the last one ending on frame n - 1."""
    starts = list(range(0, n - size + 1, size - overlap))
    if starts[-1] + size < n:
        starts.append(n - size)
    return [list(range(s, s + size)) for s in starts]


@dataclass
class NoisyWindow:
    frame_ids: list[int]
    poses: torch.Tensor  # (S, 4, 4) camera-to-window, in the window's scale
    scale: float  # window units per metre


def noisy_windows(
    gt: torch.Tensor,
    size: int = 10,
    overlap: int = 3,
    seed: int = 0,
    rot_deg: float = 0.05,
    bias_deg: float = 0.03,
    trans: float = 0.02,
) -> list[NoisyWindow]:
    gen = torch.Generator().manual_seed(seed)
    out = []
    for ids in window_ids(len(gt), size, overlap):
        steps = se3_inverse(gt[ids[:-1]]) @ gt[ids[1:]]
        n = len(steps)
        w = torch.randn(n, 3, generator=gen, dtype=torch.float64) * math.radians(rot_deg)
        w[:, 1] += math.radians(bias_deg)
        noise = make_se3(so3_exp(w), torch.randn(n, 3, generator=gen, dtype=torch.float64) * trans)
        poses = [torch.eye(4, dtype=torch.float64)]
        for step in steps @ noise:
            poses.append(poses[-1] @ step)
        poses = torch.stack(poses)
        scale = math.exp(float(torch.empty(()).uniform_(math.log(0.2), math.log(5.0), generator=gen)))
        poses[:, :3, 3] *= scale
        out.append(NoisyWindow(ids, poses, scale))
    return out


def home_scale(windows: list[NoisyWindow]) -> dict[int, float]:
    scale: dict[int, float] = {}
    for w in windows:
        for f in w.frame_ids:
            scale.setdefault(f, w.scale)
    return scale


def in_home_units(T: torch.Tensor, s_i: float, s_j: float) -> torch.Tensor:
    """GT relative pose ``T`` (camera ``j`` into camera ``i``, metres) in the units of windows of scales
    ``s_i``, ``s_j`` (window units per metre): the :meth:`PoseGraph.add_loop` convention."""
    M = T.clone()
    M[:3, :3] *= s_i / s_j
    M[:3, 3] *= s_i
    return M


def loop_edges(
    gt: torch.Tensor,
    windows: list[NoisyWindow],
    seed: int = 0,
    *,
    radius: float = 10.0,
    gap: int = 100,
    every: int = 3,
    loop_rot_deg: float = 0.1,
    loop_trans: float = 0.05,
) -> list[tuple[int, int, torch.Tensor]]:
    gen = torch.Generator().manual_seed(1000 + seed)
    scale = home_scale(windows)
    p = gt[:, :3, 3]
    out = []
    for j in range(gap + 1, len(gt), every):
        d = (p[: j - gap] - p[j]).norm(dim=-1)
        i = int(d.argmin())
        if d[i] < radius:
            w = torch.randn(3, generator=gen, dtype=torch.float64) * math.radians(loop_rot_deg)
            noise = make_se3(so3_exp(w), torch.randn(3, generator=gen, dtype=torch.float64) * loop_trans)
            T = se3_inverse(gt[i]) @ gt[j] @ noise
            out.append((i, j, in_home_units(T, scale[i], scale[j])))
    return out


def wrong_loop_edges(
    gt: torch.Tensor,
    windows: list[NoisyWindow],
    count: int,
    seed: int = 0,
    *,
    gap: int = 100,
    wrong_min: float = 200.0,
) -> list[tuple[int, int, torch.Tensor]]:
    gen = torch.Generator().manual_seed(2000 + seed)
    scale = home_scale(windows)
    p = gt[:, :3, 3]
    out = []
    while len(out) < count:
        i, j = sorted(torch.randint(0, len(gt), (2,), generator=gen).tolist())
        if j - i > gap and float((p[i] - p[j]).norm()) > wrong_min:
            w = torch.randn(3, generator=gen, dtype=torch.float64) * 0.1
            T = make_se3(so3_exp(w), torch.randn(3, generator=gen, dtype=torch.float64) * 3.0)
            out.append((i, j, in_home_units(T, scale[i], scale[j])))
    return out


DEPTH_HW = (6, 8)
DEPTH_K = torch.tensor([[6.0, 0, 3.5], [0, 6.0, 2.5], [0, 0, 1]], dtype=torch.float64)


def oracle_depth(frame: int, scale: float) -> torch.Tensor:
    """A smooth positive depth map ``DEPTH_HW`` of ``frame`` (metres times the window's ``scale``)."""
    v, u = torch.meshgrid(
        torch.arange(DEPTH_HW[0]).double(), torch.arange(DEPTH_HW[1]).double(), indexing="ij"
    )
    return (8 + 3 * torch.sin(u / 3 + 0.05 * frame) + 2 * torch.cos(v / 2 + 0.03 * frame)) * scale


def window_depth(window: NoisyWindow) -> torch.Tensor:
    """``(S, H, W)`` depth of a noisy window, in its scale."""
    return torch.stack([oracle_depth(f, window.scale) for f in window.frame_ids])


@dataclass
class OracleCase:
    """Ground truth ``(N, 4, 4)``, its noisy windows and loop edges ``(i, j, relative)``: true and wrong."""

    gt: torch.Tensor
    windows: list[NoisyWindow]
    true: list[tuple[int, int, torch.Tensor]]
    wrong: list[tuple[int, int, torch.Tensor]]


def read_poses(path: str | Path) -> torch.Tensor:
    """``(N, 4, 4)`` float64 camera-to-world poses of a KITTI-format file (12 numbers a line)."""
    from gpa_adapt.trajectory_io import load_trajectory

    return torch.from_numpy(load_trajectory(path, "kitti").poses)


def oracle_case(gt: torch.Tensor, seed: int = 0, wrong_fraction: float = 0.0, **loop_options) -> OracleCase:
    """Windows of 10 frames sharing 3 (stride 7) with noise seed ``seed``, loops from the GT revisits
    (``loop_options`` go to :func:`loop_edges`) and ``ceil(wrong_fraction * true)`` wrong loops."""
    windows = noisy_windows(gt, seed=seed)
    true = loop_edges(gt, windows, seed, **loop_options)
    wrong = (
        wrong_loop_edges(gt, windows, math.ceil(wrong_fraction * len(true)), seed) if wrong_fraction else []
    )
    return OracleCase(gt, windows, true, wrong)


_HEADINGS = [(0, 1), (1, 0), (0, -1), (-1, 0)]  # (dx, dz) of headings 0, 90, 180, 270 degrees


def city_drive(
    frames: int,
    seed: int = 0,
    *,
    blocks: int = 4,
    block_range: tuple[float, float] = (70.0, 180.0),
    radius: float = 12.0,
    step: float = 0.9,
    hill: float = 3.0,
    stop_prob: float = 0.0,
    stop_frames: tuple[int, int] = (10, 120),
) -> torch.Tensor:
    """Camera-to-world ``(frames, 4, 4)`` (OpenCV axes, y down, first pose identity) of a seeded drive.

    Streets form a ``blocks`` x ``blocks`` grid of blocks ``block_range`` metres long; at every junction
    the car goes straight (probability 1/2) or turns left or right (1/4 each; a quarter circle of
    ``radius``) if the grid goes on, so streets are revisited in both directions. Speed follows a
    smooth random profile around ``step`` metres per frame (0.6..1.4 of it, 0.55 of it in turns);
    with probability ``stop_prob`` the car brakes before a junction (1.5 m/s^2 at 10 Hz) and stands
    for ``stop_frames`` frames. The road climbs and falls by ``hill`` metres as a function of
    position, so revisits agree in height too.
    """
    rng = np.random.default_rng(seed)
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(*block_range, blocks))])
    zs = np.concatenate([[0.0], np.cumsum(rng.uniform(*block_range, blocks))])
    node = [int(rng.integers(0, blocks + 1)), int(rng.integers(0, blocks + 1))]

    def on_grid(n: list[int], d: int) -> bool:
        return 0 <= n[0] + _HEADINGS[d][0] <= blocks and 0 <= n[1] + _HEADINGS[d][1] <= blocks

    d = int(rng.integers(0, 4))
    while not on_grid(node, d):
        d = (d + 1) % 4
    x0, z0, h0 = xs[node[0]], zs[node[1]], d * math.pi / 2
    pieces, stops, total, carried = [], [], 0.0, 0.0  # pieces: (length, curvature)
    while total < frames * step * 1.5 + 100:
        nxt = [node[0] + _HEADINGS[d][0], node[1] + _HEADINGS[d][1]]
        street = abs(xs[nxt[0]] - xs[node[0]]) + abs(zs[nxt[1]] - zs[node[1]])
        node = nxt
        options = [t for t in (0, 1, -1) if on_grid(node, (d + t) % 4)]
        p = np.array([2.0 if t == 0 else 1.0 for t in options])
        turn = int(rng.choice(options, p=p / p.sum()))
        cut = radius if turn else 0.0
        pieces.append((street - carried - cut, 0.0))
        if rng.uniform() < stop_prob:
            stops.append((total + street - cut - 5.0, int(rng.integers(*stop_frames))))
        if turn:
            pieces.append((math.pi / 2 * radius, turn / radius))
        carried, d, total = cut, (d + turn) % 4, total + street
    ds = 0.02
    curvature = np.concatenate([np.full(max(1, round(length / ds)), k) for length, k in pieces])
    heading = h0 + np.concatenate([[0.0], np.cumsum(curvature * ds)])[:-1]
    x = x0 + np.concatenate([[0.0], np.cumsum(np.sin(heading) * ds)])[:-1]
    z = z0 + np.concatenate([[0.0], np.cumsum(np.cos(heading) * ds)])[:-1]
    s = np.arange(len(heading)) * ds
    knots = rng.uniform(0.6, 1.4, int(s[-1] / 150) + 2)
    speed = np.interp(s, np.linspace(0, s[-1], len(knots)), knots) * step
    window = round(15 / ds)
    turning = np.convolve(np.abs(curvature) > 0, np.ones(window) / window, mode="same") > 0
    speed = np.where(turning, np.minimum(speed, 0.55 * step), speed)
    for s_stop, _ in stops:  # brake to a crawl, then stand
        speed = np.minimum(speed, np.sqrt(2 * 0.015 * np.abs(s - s_stop)) + 0.03)
    at, pos, pending = [], 0.0, sorted(stops)
    while len(at) < frames:
        at.append(pos)
        if pending and pos >= pending[0][0]:
            at.extend([pos] * min(pending[0][1], frames - len(at)))
            pending.pop(0)
        pos += float(np.interp(pos, s, speed))
    sf = np.array(at[:frames])
    hf, xf, zf = np.interp(sf, s, heading), np.interp(sf, s, x), np.interp(sf, s, z)
    yf = -hill * np.sin(xf / 97.0) * np.cos(zf / 131.0)  # y points down
    moving = np.gradient(sf) > 1e-6
    pitch = np.zeros_like(yf)
    pitch[moving] = np.arctan(np.gradient(yf)[moving] / np.gradient(sf)[moving])
    zero = np.zeros_like(hf)
    R = so3_exp(torch.from_numpy(np.stack([zero, hf, zero], -1))) @ so3_exp(
        torch.from_numpy(np.stack([-pitch, zero, zero], -1))
    )
    poses = make_se3(R, torch.from_numpy(np.stack([xf, yf, zf], -1)))
    return se3_inverse(poses[:1]) @ poses
