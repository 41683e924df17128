"""``benchmarks/correspondence_pnp.py``: poses from patch correspondences by PnP."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from gpa_adapt.geometry import backproject, make_se3, pixel_grid, project, rotation_angle, so3_exp
from repo_scripts import load_script


@pytest.fixture(scope="module")
def pnp():
    return load_script("benchmarks/correspondence_pnp.py")


def _scene(height: int = 42, width: int = 84):
    """Three frames of a camera turning and stepping forward over a slanted, bumpy surface:
    metric ``depth (3, H, W)``, camera-to-frame-0 ``poses (3, 4, 4)``, ``K (3, 3)``."""
    K = torch.tensor([[60.0, 0.0, width / 2 - 0.5], [0.0, 60.0, height / 2 - 0.5], [0.0, 0.0, 1.0]])
    K = K.double()
    rows = torch.linspace(0.0, 1.0, height, dtype=torch.float64)[:, None]
    cols = torch.linspace(0.0, 1.0, width, dtype=torch.float64)[None, :]
    depth = (8.0 + 10.0 * rows + 3.0 * torch.sin(6.0 * cols)).expand(3, height, width).clone()
    turns = [0.0, math.radians(2.0), math.radians(4.5)]
    steps = [0.0, 0.6, 1.3]
    turn = [so3_exp(torch.tensor([0.0, a, 0.01 * a], dtype=torch.float64)) for a in turns]
    step = [torch.tensor([0.05 * s, 0.0, s], dtype=torch.float64) for s in steps]
    poses = torch.stack([make_se3(r, t) for r, t in zip(turn, step)])
    return depth, poses, K


def _flow(depth, poses, K, patch: int):
    """Exact per-patch flow to frame 0 ``(S, h, w, 2)`` (patches) and validity, pooled like the
    pre-training's ``patch_flow``."""
    points = backproject(depth, K)
    in_frame0 = torch.einsum("sij,shwj->shwi", poses[:, :3, :3], points) + poses[:, None, None, :3, 3]
    uv, _ = project(in_frame0, K)
    moved = (uv - pixel_grid(*depth.shape[-2:], dtype=uv.dtype)).permute(0, 3, 1, 2)
    flow = torch.nn.functional.avg_pool2d(moved, patch).permute(0, 2, 3, 1) / patch
    return flow, torch.ones(flow.shape[:-1], dtype=torch.bool)


def test_exact_per_pixel_correspondences_give_the_true_poses(pnp):
    depth, poses, K = _scene()
    flow, valid = _flow(depth, poses, K, patch=1)
    solved = pnp.solve_window(flow, pnp.patch_points(valid, depth, K, 1), K, patch=1, threshold_px=0.5)
    assert solved is not None
    assert torch.allclose(solved, poses, atol=1e-6)


def test_patch_pooled_correspondences_are_close_but_not_exact(pnp):
    depth, poses, K = _scene()
    flow, valid = _flow(depth, poses, K, patch=14)
    solved = pnp.solve_window(flow, pnp.patch_points(valid, depth, K, 14), K, patch=14)
    assert solved is not None
    angle = torch.rad2deg(rotation_angle(solved[1:, :3, :3].transpose(-1, -2) @ poses[1:, :3, :3]))
    assert float(angle.max()) < 0.3
    assert float((solved[1:, :3, 3] - poses[1:, :3, 3]).norm(dim=-1).max()) < 0.15


def test_noisy_correspondences_give_worse_poses(pnp):
    depth, poses, K = _scene()
    flow, valid = _flow(depth, poses, K, patch=1)
    noisy = flow + 2.0 * torch.randn(flow.shape, generator=torch.Generator().manual_seed(0), dtype=flow.dtype)
    solved = pnp.solve_window(noisy, pnp.patch_points(valid, depth, K, 1), K, patch=1, threshold_px=10.0)
    error = float((solved[1:, :3, 3] - poses[1:, :3, 3]).norm(dim=-1).max())
    assert 1e-4 < error < 0.5


def test_a_frame_with_too_few_patches_gives_no_solution(pnp):
    depth, poses, K = _scene()
    flow, valid = _flow(depth, poses, K, patch=14)
    valid[2] = False
    valid[2, 0, :5] = True  # five patches: PnP needs six
    assert pnp.solve_window(flow, pnp.patch_points(valid, depth, K, 14), K, patch=14) is None


def test_far_patches_are_left_out(pnp):
    depth, poses, K = _scene()
    depth[:, :, :42] = pnp.MAX_DEPTH + 1.0
    _, valid = _flow(depth, poses, K, patch=14)
    (points, centres, keep), _ = pnp.patch_points(valid, depth, K, 14)
    assert len(points) == len(centres) == keep.sum() == valid[1].sum() // 2
    assert bool((centres[:, 0] > 42 - 14).all())


def test_the_probe_loads_from_safetensors_and_from_a_state(pnp, tmp_path: Path):
    weights = {"linear.weight": torch.randn(2, 8), "linear.bias": torch.randn(2)}
    save_file(weights, tmp_path / "probe.safetensors")
    torch.save({"flow_probe": weights, "step": 3}, tmp_path / "state.pt")
    for name in ("probe.safetensors", "state.pt"):
        linear = pnp.load_probe(tmp_path / name, width=4)
        assert torch.equal(linear.weight, weights["linear.weight"])
        assert torch.equal(linear.bias, weights["linear.bias"])


@pytest.mark.slow
def test_the_packaged_camera_head_reads_out_what_its_probe_knows(pnp):
    """The committed finding: the camera head is as good as PnP on its aggregator's correspondence,
    and exact patch correspondence would beat constant velocity."""
    stand_in = pnp.StandIn(pnp.PACKAGED, pnp.PACKAGED_STATE)
    m = pnp.budget(stand_in, noise_px=(1.0,))
    assert m["exact_centre_ratio"] < 1.0
    assert 0.8 < m["probe_centre_ratio"] / m["network_centre_ratio"] < 1.25
    assert m["noise1.0_centre_ratio"] < m["probe_centre_ratio"]
    trained = pnp.training_streets(stand_in, 2)
    assert trained["probe_flow_l1"] < m["probe_flow_l1"]  # it knows its own streets better
