"""Chained inference with oracle windows: GT relative poses and depth, each window at its own scale."""

from __future__ import annotations

import math

import pytest
import torch

from gpa_adapt.errors import ConfigError, DataError
from gpa_adapt.geometry.camera import backproject
from gpa_adapt.geometry.se3 import make_se3, se3_inverse, so3_exp
from gpa_adapt.inference import (
    TrajectoryChainer,
    WindowPrediction,
    chain_windows,
    predict_trajectory,
)
from gpa_adapt.metrics import align_trajectory, evaluate_trajectories

H, W = 24, 32
K = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]], dtype=torch.float64)


def gt_trajectory(n: int) -> torch.Tensor:
    """A car-like path: forward along z with a slow turn and a little bounce, ``(n, 4, 4)``."""
    s = torch.arange(n, dtype=torch.float64)
    yaw = 0.04 * s
    R = so3_exp(torch.stack([0.01 * torch.sin(s), yaw, 0 * s], dim=-1))
    t = torch.stack([8 * (1 - torch.cos(yaw)), 0.05 * torch.sin(s), 8 * torch.sin(yaw) + 0.2 * s], dim=-1)
    return make_se3(R, t)


def gt_depth(frame: int) -> torch.Tensor:
    """A smooth, frame-dependent positive depth map ``(H, W)`` (need not be one consistent scene)."""
    v, u = torch.meshgrid(torch.arange(H).double(), torch.arange(W).double(), indexing="ij")
    return 6 + 2 * torch.sin(u / 5 + 0.3 * frame) + 1.5 * torch.cos(v / 4) + 0.1 * frame


def oracle_window(
    frame_ids: list[int], gt: torch.Tensor, scale: float, conf: bool = True
) -> WindowPrediction:
    rel = se3_inverse(gt[frame_ids[0]]) @ gt[frame_ids]
    rel[:, :3, 3] *= scale
    depth = torch.stack([gt_depth(f) for f in frame_ids]) * scale
    c = 1 + torch.rand(depth.shape, generator=torch.Generator().manual_seed(frame_ids[0])) if conf else None
    return WindowPrediction(poses=rel.float(), depth=depth.float(), conf=c, intrinsics=K.float())


def window_ids(n: int, size: int, overlap: int) -> list[list[int]]:
    starts = list(range(0, n - size + 1, size - overlap))
    if starts[-1] + size < n:
        starts.append(n - size)
    return [list(range(s, s + size)) for s in starts]


def oracle_stream(n: int = 40, size: int = 10, overlap: int = 3, seed: int = 0):
    gt = gt_trajectory(n)
    gen = torch.Generator().manual_seed(seed)
    scales = torch.exp(torch.empty(100).uniform_(math.log(0.2), math.log(5.0), generator=gen)).tolist()
    return gt, [
        (ids, oracle_window(ids, gt, scales[k])) for k, ids in enumerate(window_ids(n, size, overlap))
    ]


@pytest.mark.parametrize("align", ["sim3", "depth"])
@pytest.mark.parametrize("overlap", [1, 3])
def test_chaining_recovers_gt_up_to_one_sim3(align, overlap):
    gt, stream = oracle_stream(overlap=overlap)
    frames = list(chain_windows(stream, align=align))
    assert [f.frame_id for f in frames] == list(range(40))
    est = torch.stack([f.pose for f in frames])
    aligned, transform = align_trajectory(est, gt, "sim3")
    assert (aligned[:, :3, 3] - gt[:, :3, 3]).norm(dim=-1).max().item() < 1e-4
    # rotations too, and the world scale is the first window's: depth scales follow the poses
    rot_err = (aligned[:, :3, :3] - gt[:, :3, :3]).abs().max().item()
    assert rot_err < 1e-5
    for f in frames:  # depth is in the chained scale: the global Sim(3) maps it to GT depth
        torch.testing.assert_close(f.depth.double() * transform.s, gt_depth(f.frame_id), rtol=1e-4, atol=0)


def test_no_scale_alignment_fails_to_recover_gt():
    gt, stream = oracle_stream()
    est = torch.stack([f.pose for f in chain_windows(stream, align="none")])
    res = evaluate_trajectories(gt, est, align="sim3", kitti=False)
    path = (gt[1:, :3, 3] - gt[:-1, :3, 3]).norm(dim=-1).sum().item()
    assert res["ate.rmse"] > 0.05 * path
    # with every window at the same (metric) scale, "none" is exact
    same = [(ids, oracle_window(ids, gt, 1.0)) for ids, _ in stream]
    est = torch.stack([f.pose for f in chain_windows(same, align="none")])
    torch.testing.assert_close(est, gt, atol=1e-4, rtol=0)


def test_sim3_alignment_survives_low_confidence_outliers():
    gt, stream = oracle_stream()
    corrupted = []
    for ids, pred in stream:
        depth, conf = pred.depth.clone(), pred.conf.clone()
        depth[:, :4, :] *= 3.0  # wrong depth in the top rows ...
        conf[:, :4, :] = 0.5  # ... flagged by low confidence
        corrupted.append((ids, WindowPrediction(pred.poses, depth, conf, pred.intrinsics)))
    est = torch.stack([f.pose for f in chain_windows(corrupted, align="sim3")])
    aligned, _ = align_trajectory(est, gt, "sim3")
    assert (aligned[:, :3, 3] - gt[:, :3, 3]).norm(dim=-1).max().item() < 1e-4


def test_backproject_matches_pinhole_projection():
    depth = gt_depth(3)
    pts = backproject(depth, K)
    uvw = pts @ K.T
    torch.testing.assert_close(uvw[..., 2], depth)
    v, u = torch.meshgrid(torch.arange(H).double(), torch.arange(W).double(), indexing="ij")
    torch.testing.assert_close(uvw[..., 0] / uvw[..., 2], u)
    torch.testing.assert_close(uvw[..., 1] / uvw[..., 2], v)


def test_chaining_bad_input():
    gt = gt_trajectory(20)
    chainer = TrajectoryChainer("sim3")
    chainer.push(list(range(10)), oracle_window(list(range(10)), gt, 1.0))
    with pytest.raises(DataError, match="shares no frame with the previous window"):
        chainer.push(list(range(10, 20)), oracle_window(list(range(10, 20)), gt, 1.0))
    bad = oracle_window(list(range(10)), gt, 1.0)
    with pytest.raises(DataError, match="has 10 poses for a window of 9 frames"):
        TrajectoryChainer().push(list(range(9)), bad)
    with pytest.raises(DataError, match="chaining align must be one of"):
        TrajectoryChainer("umeyama")


class ToySequence:
    """Frames whose red channel encodes the frame index, so an oracle can tell which frames it sees."""

    def __init__(self, n: int, with_gt: bool = True) -> None:
        self.name = "toy"
        self._n = n
        self._gt = gt_trajectory(n)
        self.with_gt = with_gt

    def __len__(self) -> int:
        return self._n

    def frame(self, index: int) -> torch.Tensor:
        img = torch.full((3, H, W), 0.5)
        img[0] = index / 1000.0
        return img

    @property
    def K(self) -> torch.Tensor:
        return K.float()

    @property
    def timestamps(self) -> torch.Tensor:
        return 50.0 + 0.1 * torch.arange(self._n, dtype=torch.float64)

    @property
    def gt_poses(self) -> torch.Tensor | None:
        return self._gt if self.with_gt else None


class Oracle:
    """``images -> WindowPrediction`` from GT, a random scale per window, no intrinsics (window K used)."""

    def __init__(self, gt: torch.Tensor, seed: int = 0) -> None:
        self.gt, self.gen, self.calls = gt, torch.Generator().manual_seed(seed), 0

    def __call__(self, images: torch.Tensor) -> WindowPrediction:
        self.calls += 1
        ids = (images[:, 0, 0, 0] * 1000).round().long().tolist()
        scale = float(torch.empty(()).uniform_(0.3, 3.0, generator=self.gen))
        pred = oracle_window(ids, self.gt, scale)
        return WindowPrediction(pred.poses, pred.depth, pred.conf, None)


def test_predict_trajectory_end_to_end_with_oracle():
    seq = ToySequence(33)
    oracle = Oracle(seq.gt_poses)
    result = predict_trajectory(oracle, seq, window=8, overlap=2, align="sim3", resize=(H, W), progress=False)
    assert result.frame_ids.tolist() == list(range(33))
    assert oracle.calls == len(result.scales) == 6  # starts 0, 6, 12, 18, 24 and the end window 25
    torch.testing.assert_close(result.timestamps, 50.0 + 0.1 * torch.arange(33, dtype=torch.float64))
    res = evaluate_trajectories(result.gt_poses, result.poses, align="sim3", kitti=False)
    assert res["ate.rmse"] < 1e-4
    assert result.depths is None
    with pytest.raises(ConfigError, match=r"overlap must be an integer in \[1, window - 1\]"):
        predict_trajectory(oracle, seq, window=8, overlap=8, resize=(H, W), progress=False)


def test_robust_sim3_resists_confident_outliers():
    """Confidently wrong depth on part of the shared frames: plain least squares is pulled off, the
    robust fit (median-ratio start, Tukey IRLS) ignores it."""
    gt, stream = oracle_stream()
    corrupted = []
    for k, (ids, pred) in enumerate(stream):
        depth = pred.depth.clone()
        if k % 2:  # odd windows disagree with their neighbours on 1/8 of the pixels, at full confidence
            depth[:, :3, :] *= 2.0
        corrupted.append((ids, WindowPrediction(pred.poses, depth, torch.ones_like(depth), pred.intrinsics)))
    errors = {}
    for iters in (0, 3):
        est = torch.stack([f.pose for f in chain_windows(corrupted, align="sim3", irls_iters=iters)])
        errors[iters] = evaluate_trajectories(gt, est, align="sim3", kitti=False)["ate.rmse"]
    assert errors[0] > 0.1 and errors[3] < 1e-4
