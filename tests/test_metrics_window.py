"""window_pose_errors: the per-window Sim(3) centre error and rotation error, on hand-built windows."""

import math

import torch

from gpa_adapt.geometry import make_se3, so3_exp
from gpa_adapt.metrics import window_pose_errors


def _turning_window(frames: int = 6) -> torch.Tensor:
    """Camera-to-world poses of a car turning left at 3 deg per frame, one unit per frame."""
    poses = []
    for i in range(frames):
        yaw = math.radians(3.0 * i)
        rot = so3_exp(torch.tensor([0.0, yaw, 0.0], dtype=torch.float64))
        centre = torch.tensor([math.sin(yaw) * i, 0.0, math.cos(yaw) * i], dtype=torch.float64)
        poses.append(make_se3(rot, centre))
    return torch.stack(poses)


def test_a_scaled_copy_of_the_truth_has_no_error():
    truth = _turning_window()
    est = truth.clone()
    est[:, :3, 3] *= 0.37
    centre, rot = window_pose_errors(est, truth)
    assert centre < 1e-9 and rot < 1e-6


def test_a_collapsed_window_scores_the_spread_of_the_truth():
    truth = _turning_window()
    est = torch.eye(4, dtype=torch.float64).repeat(6, 1, 1)
    centre, rot = window_pose_errors(est, truth)
    gt = truth[:, :3, 3]
    expected = float(((gt - gt.mean(0)) ** 2).sum(-1).mean().sqrt())
    assert abs(centre - expected) < 1e-9
    # no rotation predicted: frame i is 3*i degrees off, mean over frames 1..5 = 9 degrees
    assert abs(rot - 9.0) < 1e-6


def test_a_wrong_rotation_is_measured_in_degrees():
    truth = _turning_window()
    est = truth.clone()
    tilt = so3_exp(torch.tensor([math.radians(2.0), 0.0, 0.0], dtype=torch.float64))
    est[1:, :3, :3] = est[1:, :3, :3] @ tilt
    _, rot = window_pose_errors(est, truth)
    assert abs(rot - 2.0) < 1e-6
