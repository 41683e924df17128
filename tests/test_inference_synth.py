"""Chaining with realistic depth from the synthetic renderer (slow: rendering takes a while on CPU)."""

from __future__ import annotations

import math

import pytest
import torch

from gpa_adapt.geometry.se3 import se3_inverse
from gpa_adapt.inference import WindowPrediction, chain_windows
from gpa_adapt.metrics import evaluate_trajectories

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def scene():
    from gpa_adapt.synth import render_sequence

    return render_sequence(preset="clear", frames=40, size=(64, 208), seed=0)


def oracle_stream(scene, size: int = 10, overlap: int = 3):
    gen = torch.Generator().manual_seed(3)
    n = scene.poses.shape[0]
    starts = list(range(0, n - size + 1, size - overlap))
    if starts[-1] + size < n:
        starts.append(n - size)
    for start in starts:
        ids = list(range(start, start + size))
        scale = math.exp(float(torch.empty(()).uniform_(math.log(0.2), math.log(5.0), generator=gen)))
        rel = se3_inverse(scene.poses[start]) @ scene.poses[ids]
        rel[:, :3, 3] *= scale
        yield ids, WindowPrediction(rel, scene.depth[ids] * scale, None, scene.K)


@pytest.mark.parametrize("align", ["sim3", "depth"])
def test_rendered_depth_chains_to_gt(scene, align):
    est = torch.stack([f.pose for f in chain_windows(oracle_stream(scene), align=align)])
    res = evaluate_trajectories(scene.poses, est, align="sim3", kitti=False)
    assert res["ate.rmse"] < 1e-4


def test_rendered_depth_without_scale_alignment_fails(scene):
    est = torch.stack([f.pose for f in chain_windows(oracle_stream(scene), align="none")])
    res = evaluate_trajectories(scene.poses, est, align="sim3", kitti=False)
    assert res["ate.rmse"] > 0.1
