"""``benchmarks/translation_signal.py``: the rotation / translation split of where pixels land."""

from __future__ import annotations

import math

import pytest
import torch

from gpa_adapt.geometry import make_se3, so3_exp
from repo_scripts import load_script


@pytest.fixture(scope="module")
def signal():
    return load_script("benchmarks/translation_signal.py")


def _K(f: float = 50.0) -> torch.Tensor:
    return torch.tensor([[f, 0.0, 20.0], [0.0, f, 10.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def test_a_sideways_step_moves_every_pixel_by_f_t_over_depth(signal):
    depth = torch.full((2, 20, 40), 10.0, dtype=torch.float64)
    poses = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    poses[1, 0, 3] = 0.4  # frame 1's camera 0.4 m to the right of frame 0's
    rotation, translation, valid = signal.displacement_parts(depth, poses, _K())
    assert valid.all()
    assert torch.allclose(rotation, torch.zeros_like(rotation))
    assert torch.allclose(translation[1], torch.full((20, 40), 50.0 * 0.4 / 10.0, dtype=torch.float64))
    assert torch.allclose(translation[0], torch.zeros(20, 40, dtype=torch.float64))


def test_a_pure_turn_has_no_translation_part(signal):
    depth = torch.linspace(3.0, 30.0, 20 * 40, dtype=torch.float64).reshape(1, 20, 40).repeat(2, 1, 1)
    turn = so3_exp(torch.tensor([0.0, math.radians(2.0), 0.0], dtype=torch.float64))
    still = torch.zeros(3, dtype=torch.float64)
    poses = torch.stack([torch.eye(4, dtype=torch.float64), make_se3(turn, still)])
    rotation, translation, valid = signal.displacement_parts(depth, poses, _K())
    assert torch.allclose(translation[valid], torch.zeros_like(translation[valid]), atol=1e-9)
    # a 2-degree yaw moves the principal point's pixel by f * tan(2 deg) columns
    assert rotation[1, 10, 20] == pytest.approx(50.0 * math.tan(math.radians(2.0)), rel=1e-6)


def test_patch_mean_ignores_invalid_pixels_and_drops_mostly_empty_patches(signal):
    values = torch.arange(16, dtype=torch.float64).reshape(1, 4, 4)
    valid = torch.ones(1, 4, 4, dtype=torch.bool)
    valid[0, :2, 2:] = False  # the top-right 2x2 patch is empty
    valid[0, 2, 0] = False  # one pixel of the bottom-left patch is missing
    mean, ok = signal.patch_mean(values, valid, 2)
    assert ok.tolist() == [[[True, False], [True, True]]]
    assert mean[0, 1, 0] == pytest.approx((9 + 12 + 13) / 3)
    assert mean[0, 0, 0] == pytest.approx((0 + 1 + 4 + 5) / 4)


def test_readout_probe_scores_the_committed_probe_and_trains_two_fresh_ones(signal):
    """On the committed pre-training state (benchmarks/results/pretrain/state.pt)."""
    rows = signal.readout_probe(2, sequences=1, batch=2, report_every=1, frames=12)
    assert [row["step"] for row in rows] == [1, 2]
    last = rows[-1]
    # the committed probe was trained with the aggregator: it places patches far better than zero flow
    assert last["committed"] < 0.6 * last["zero"]
    assert all(math.isfinite(last[name]) and last[name] > 0 for name in ("linear", "mlp"))
