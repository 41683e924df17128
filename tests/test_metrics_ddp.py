"""Trajectory and depth metrics under a real two-process (gloo) DDP sync equal the single-process result."""

from __future__ import annotations

import os
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from gpa_adapt.geometry.se3 import make_se3, so3_exp
from gpa_adapt.metrics import AbsoluteTrajectoryError, DepthErrors, KittiOdometryError, RelativePoseError

pytestmark = pytest.mark.slow


def trajectories(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    n = 60 + 10 * seed  # different lengths per rank
    s = torch.arange(n, dtype=torch.float64)
    gt = make_se3(
        so3_exp(torch.stack([0 * s, 0.02 * s, 0 * s], -1)), torch.stack([s.sin(), 0 * s, 2 * s], -1)
    )
    est = gt.clone()
    est[:, :3, 3] = 0.5 * est[:, :3, 3] + 0.05 * torch.randn(n, 3, generator=gen, dtype=torch.float64)
    return est, gt


def depth_maps(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Sparse ground truth and a prediction; rank 1 has three times as many images as rank 0."""
    gen = torch.Generator().manual_seed(seed)
    gt = torch.rand(2 + 4 * seed, 12, 20, generator=gen, dtype=torch.float64) * 50.0
    gt[torch.rand(gt.shape, generator=gen) < 0.7] = 0.0
    noise = torch.randn(gt.shape, generator=gen, dtype=torch.float64)
    pred = 0.3 * gt.clamp(min=1.0) * torch.exp(0.2 * noise)
    return pred, gt


def metrics():
    return [AbsoluteTrajectoryError(), RelativePoseError(), KittiOdometryError(lengths=(20.0, 40.0))]


def worker(rank: int, port: int, queue) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=2)
    try:
        out = []
        for metric in metrics():
            metric.update(*trajectories(rank))
            out.append({k: v.item() for k, v in metric.compute().items()})
        depth = DepthErrors()
        depth.update(*depth_maps(rank))
        out.append({k: v.item() for k, v in depth.compute().items()})
        if rank == 0:
            queue.put(out)
    finally:
        dist.destroy_process_group()


def test_two_rank_sync_matches_single_process():
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    procs = [ctx.Process(target=worker, args=(rank, port, queue)) for rank in range(2)]
    for p in procs:
        p.start()
    result = queue.get(timeout=120)
    for p in procs:
        p.join(timeout=60)
    expected = []
    for metric in metrics():
        for seed in range(2):
            metric.update(*trajectories(seed))
        expected.append({k: v.item() for k, v in metric.compute().items()})
    depth = DepthErrors()
    for seed in range(2):
        depth.update(*depth_maps(seed))
    expected.append({k: v.item() for k, v in depth.compute().items()})
    assert expected[-1]["images"] == 8
    assert len(result) == len(expected)
    for got, want in zip(result, expected):
        assert got.keys() == want.keys()
        for key in want:
            assert got[key] == pytest.approx(want[key], rel=1e-9), key
