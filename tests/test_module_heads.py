"""GPA reading of VGGT-typed head outputs: poses, scene K, metric depth, fresh camera-head init."""

from __future__ import annotations

import math

import pytest
import torch

from gpa_adapt.adapt.heads import gpa_camera, gpa_depth, init_fresh_camera_head, vggt_camera
from gpa_adapt.backbone import VGGTConfig, build_vggt, extri_intri_to_pose_encoding
from gpa_adapt.geometry import make_se3, se3_inverse, so3_exp


def _random_c2w(frames: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    R = so3_exp(0.3 * torch.randn(frames, 3, generator=g, dtype=torch.float64))
    t = torch.randn(frames, 3, generator=g, dtype=torch.float64)
    return make_se3(R, t)


def _K(fx: float, fy: float, cx: float, cy: float) -> torch.Tensor:
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)


def test_gpa_camera_reanchors_on_frame0_and_keeps_relative_motion():
    height, width = 28, 56
    c2w = _random_c2w(5, seed=1)  # frame 0 deliberately not the identity
    K = _K(40.0, 42.0, 27.5, 13.5)
    encoding = extri_intri_to_pose_encoding(se3_inverse(c2w)[None], K.expand(1, 5, 3, 3), (height, width))
    poses, _ = gpa_camera(encoding.double(), (height, width), K[None])
    expected = se3_inverse(c2w[:1]) @ c2w
    assert torch.allclose(poses[0, 0], torch.eye(4, dtype=poses.dtype), atol=1e-5)
    assert torch.allclose(poses[0].double(), expected, atol=1e-4)


def test_gpa_camera_focal_matches_data_and_is_bounded():
    height, width = 28, 56
    data_K = _K(40.0, 42.0, 27.5, 13.5)[None]
    # raw encoding with the data set's FoV: predicted K equals the data K (principal point offset 0)
    enc = torch.zeros(1, 3, 9, dtype=torch.float64)
    enc[..., 6] = 1.0
    enc[..., 7] = 2 * math.atan((height / 2) / 42.0)
    enc[..., 8] = 2 * math.atan((width / 2) / 40.0)
    _, K = gpa_camera(enc, (height, width), data_K, focal_range=0.25, principal_range=0.05)
    assert torch.allclose(K.double(), data_K, atol=1e-4)
    # a nearly closed FoV (huge focal) and a large frame-0 translation stay inside the bounds
    enc[..., 7:] = 1e-3
    enc[:, 0, 0:2] = 50.0
    _, K = gpa_camera(enc, (height, width), data_K, focal_range=0.25, principal_range=0.05)
    assert K[0, 0, 0].item() == pytest.approx(40.0 * 1.25, rel=1e-3)
    assert K[0, 1, 1].item() == pytest.approx(42.0 * 1.25, rel=1e-3)
    assert K[0, 0, 2].item() == pytest.approx(27.5 + 0.05 * width, rel=1e-4)
    assert K[0, 1, 2].item() == pytest.approx(13.5 + 0.05 * height, rel=1e-4)


def test_gpa_depth_is_monodepth2_inverse_depth():
    min_depth, max_depth = 0.1, 100.0
    raw = torch.tensor([0.0, 1.0, 3.0, 1e40]).reshape(1, 1, 1, 4, 1)
    depth, disp = gpa_depth(raw, min_depth, max_depth)
    sigma = torch.tensor([1.0, 0.5, 0.25, 0.0])  # 1 / (1 + d): larger head output = farther
    expected_disp = 1 / max_depth + (1 / min_depth - 1 / max_depth) * sigma
    assert depth.shape == (1, 1, 1, 4)
    assert torch.allclose(disp[0, 0, 0], expected_disp, rtol=1e-6)
    assert torch.allclose(depth[0, 0, 0], 1 / expected_disp, rtol=1e-6)
    assert depth.min() >= min_depth * (1 - 1e-6) and depth.max() <= max_depth * (1 + 1e-6)


def test_vggt_reading_matches_pose_encoding_convention():
    c2w = _random_c2w(4, seed=2)
    c2w = se3_inverse(c2w[:1]) @ c2w  # VGGT world = frame 0
    K = _K(30.0, 30.0, 28.0, 14.0)
    enc = extri_intri_to_pose_encoding(se3_inverse(c2w)[None], K.expand(1, 4, 3, 3), (28, 56))
    poses, K_pred = vggt_camera(enc, (28, 56))
    assert torch.allclose(poses[0].double(), c2w, atol=1e-4)
    assert torch.allclose(K_pred[0].double(), K, atol=1e-3)


def test_fresh_camera_head_starts_at_identity_motion():
    torch.manual_seed(0)
    model = build_vggt(VGGTConfig.preset("tiny").with_heads(["camera", "depth"]))
    init_fresh_camera_head(model.camera_head, init_fov_deg=60.0, aspect_hw=0.5)
    images = torch.rand(1, 3, 3, 28, 56)
    tokens, _ = model.aggregator(images)
    encoding = model.camera_head(tokens)[-1]
    data_K = _K(48.0, 48.0, 27.5, 13.5)[None].float()
    poses, K = gpa_camera(encoding, (28, 56), data_K)
    assert torch.allclose(poses, torch.eye(4).expand_as(poses), atol=1e-6)
    assert encoding[0, 0, 8].item() == pytest.approx(math.radians(60.0), abs=1e-6)
    assert encoding[0, 0, 7].item() == pytest.approx(
        2 * math.atan(0.5 * math.tan(math.radians(30.0))), abs=1e-6
    )
    assert torch.allclose(K[0, :2, 2], data_K[0, :2, 2])


def test_vggt_depth_reading_keeps_a_pretrained_heads_depth_within_the_range():
    from gpa_adapt.adapt.heads import vggt_depth

    raw = torch.tensor([0.01, 0.3, 3.0, 500.0]).reshape(1, 1, 1, 4, 1)
    depth, disp = vggt_depth(raw, 0.05, 80.0)
    torch.testing.assert_close(depth[0, 0, 0], torch.tensor([0.05, 0.3, 3.0, 80.0]))
    torch.testing.assert_close(disp, 1 / depth)
    # the monodepth2 reading compresses the same head's depths (why pretrained heads read as vggt)
    squeezed, _ = gpa_depth(raw, 0.05, 80.0)
    assert float(squeezed[0, 0, 0, 2] / squeezed[0, 0, 0, 1]) < 0.5 * 3.0 / 0.3


def test_depth_reading_auto_follows_the_initialisation():
    from gpa_adapt.errors import ConfigError
    from gpa_adapt.recipe import load_recipe

    assert load_recipe("bench").heads.depth_reading == "vggt"  # backbone.init: full
    assert load_recipe("base").heads.depth_reading == "monodepth2"  # fresh heads
    assert load_recipe("bench", ["backbone.init=heads"]).heads.depth_reading == "monodepth2"
    assert load_recipe("base", ["heads.depth_reading=vggt"]).heads.depth_reading == "vggt"
    with pytest.raises(ConfigError, match=r"heads\.depth_reading"):
        load_recipe("base", ["heads.depth_reading=linear"])
