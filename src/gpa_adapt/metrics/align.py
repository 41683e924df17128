"""Trajectory alignment for evaluation: Umeyama on positions, after re-anchoring on the first pose.

The fits themselves live in :mod:`gpa_adapt.geometry.sim3`; this module applies them to whole
trajectories the way evo (``-as`` / ``-a`` / ``-s``) and kitti-odom-eval (``7dof`` / ``6dof`` /
``scale``) do.
"""

from __future__ import annotations

import torch
from torch import Tensor

from gpa_adapt.geometry.sim3 import UMEYAMA_MODES, Similarity, umeyama

__all__ = ["ALIGN_MODES", "Similarity", "align_trajectory", "umeyama"]

ALIGN_MODES = UMEYAMA_MODES
"""Alignment modes of the trajectory metrics: ``sim3`` (monocular), ``se3``, ``scale``, ``none``."""


def align_trajectory(est: Tensor, gt: Tensor, mode: str = "sim3") -> tuple[Tensor, Similarity]:
    """Align estimated poses ``(N, 4, 4)`` to reference poses ``(N, 4, 4)`` using their positions.

    Returns the aligned estimate (float64) and the similarity that maps the estimate onto ``gt``.
    """
    est = est.to(torch.float64)
    gt = gt.to(device=est.device, dtype=torch.float64)
    transform = umeyama(est[:, :3, 3], gt[:, :3, 3], mode=mode)
    return transform.apply_poses(est), transform
