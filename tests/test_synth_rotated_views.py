"""``rotated_views``: exact images, depth and poses of rendered frames seen by turned cameras."""

from __future__ import annotations

import math

import pytest
import torch

from gpa_adapt.errors import ConfigError
from gpa_adapt.geometry import se3_inverse, so3_exp
from gpa_adapt.geometry.warp import inverse_warp
from gpa_adapt.synth import render_sequence, rotated_views

SIZE = (40, 120)
MARGIN = (8, 24)


@pytest.fixture(scope="module")
def margin_render():
    big = (SIZE[0] + 2 * MARGIN[0], SIZE[1] + 2 * MARGIN[1])
    return render_sequence("clear", 8, size=big, seed=3, route="curves", focal_scale=SIZE[1] / big[1])


def views(seq, idx, rotations):
    return rotated_views(seq.images[idx], seq.depth[idx], seq.poses[idx], seq.K, rotations, SIZE)


def test_identity_rotations_give_the_centre_crop(margin_render):
    idx = torch.tensor([0, 3])
    images, depth, poses, K = views(margin_render, idx, torch.eye(3).expand(2, 3, 3))
    rows = slice(MARGIN[0], MARGIN[0] + SIZE[0])
    cols = slice(MARGIN[1], MARGIN[1] + SIZE[1])
    torch.testing.assert_close(images, margin_render.images[idx][..., rows, cols], atol=1e-4, rtol=0)
    torch.testing.assert_close(depth, margin_render.depth[idx][..., rows, cols], atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(poses, margin_render.poses[idx].double())
    assert K[0, 2] == pytest.approx(float(margin_render.K[0, 2]) - MARGIN[1])
    assert K[1, 2] == pytest.approx(float(margin_render.K[1, 2]) - MARGIN[0])


def photometric_error(images, depth, poses, K) -> float:
    """Mean |I_t - warp(I_s)| over valid pixels, target frame 1 from source frame 0 (exact geometry)."""
    target_to_source = (se3_inverse(poses[0]) @ poses[1]).float()[None]
    Kf = K.float()[None]
    result = inverse_warp(images[:1], depth[:1], depth[1:], target_to_source, Kf)
    valid = result.valid[0] & (depth[1] > 0)
    return float((result.warped[0] - images[1]).abs().mean(0)[valid].mean())


def test_turned_views_stay_photometrically_consistent_with_their_poses(margin_render):
    idx = torch.tensor([2, 4])
    plain = views(margin_render, idx, torch.eye(3).expand(2, 3, 3))
    turns = torch.tensor([[0.02, 0.09, -0.02], [-0.02, -0.07, 0.02]], dtype=torch.float64)  # ~5 deg yaw
    turned = views(margin_render, idx, so3_exp(turns))
    consistent = photometric_error(*turned)
    # the same turned images with the *unturned* poses: what a wrong pose update would give
    wrong = photometric_error(turned[0], turned[1], plain[2], turned[3])
    assert consistent < 1.5 * photometric_error(*plain) + 1e-3
    assert wrong > 3 * consistent
    relative = (se3_inverse(turned[2][0]) @ turned[2][1])[:3, :3]
    plain_relative = (se3_inverse(plain[2][0]) @ plain[2][1])[:3, :3]
    extra = math.degrees(float(torch.arccos(((plain_relative.T @ relative).trace() - 1) / 2)))
    assert extra > 8.0  # the two turns (about 5 and 4 deg of opposite yaw) add up between the frames


def test_crop_larger_than_the_frames_is_refused(margin_render):
    with pytest.raises(ConfigError, match="larger than the frames"):
        rotated_views(
            margin_render.images[:1],
            margin_render.depth[:1],
            margin_render.poses[:1],
            margin_render.K,
            torch.eye(3)[None],
            (200, 400),
        )
