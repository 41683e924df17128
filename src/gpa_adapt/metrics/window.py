"""Per-window pose errors: how well the poses *inside* one window match, free of chaining and scale.

A window's camera centres are Sim(3)-fitted to ground truth on their own (the window's scale and
frame are unknown to a monocular network), so the error says whether the network got the shape of
the path right, not its place in the chain.
"""

from __future__ import annotations

import torch
from torch import Tensor

from gpa_adapt.geometry import rotation_angle
from gpa_adapt.metrics.align import umeyama

__all__ = ["window_pose_errors"]


def window_pose_errors(poses: Tensor, truth: Tensor) -> tuple[float, float]:
    """Camera-centre RMSE after a Sim(3) fit and mean rotation error (deg) of one window.

    ``poses`` and ``truth`` are camera-to-world ``(S, 4, 4)`` relative to the window's first frame
    (frame 0 = identity). Centres that do not move (a collapsed estimate) cannot be fitted; they are
    scored as if placed at the mean of the true centres, where the best fit of a single point puts
    them. Rotation errors are the angles of ``R_est^T R_gt`` over frames 1..S-1.
    """
    est, gt = poses[:, :3, 3].double(), truth[:, :3, 3].double()
    aligned = umeyama(est, gt).apply_points(est) if float(est.std(0).norm()) > 1e-9 else gt.mean(0)
    centre = float(((aligned - gt) ** 2).sum(-1).mean().sqrt())
    rel = poses[1:, :3, :3].double().transpose(-1, -2) @ truth[1:, :3, :3].double()
    return centre, float(torch.rad2deg(rotation_angle(rel)).mean())
