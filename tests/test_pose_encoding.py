"""Pose encoding <-> camera matrices: hand-computed cases, round trips, reference vectors."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from gpa_adapt.backbone import extri_intri_to_pose_encoding, pose_encoding_to_extri_intri
from gpa_adapt.errors import ConfigError
from gpa_adapt.geometry.se3 import matrix_to_quaternion, quaternion_to_matrix

DATA = Path(__file__).parent / "data"


def _random_rotations(n: int, generator: torch.Generator) -> torch.Tensor:
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    return quaternion_to_matrix(q / q.norm(dim=-1, keepdim=True))


def test_quaternion_about_z_axis_and_non_unit_scaling():
    angle = 0.7
    q = torch.tensor([0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)], dtype=torch.float64)
    expected = torch.tensor(
        [[math.cos(angle), -math.sin(angle), 0.0], [math.sin(angle), math.cos(angle), 0.0], [0.0, 0.0, 1.0]],
        dtype=torch.float64,
    )
    torch.testing.assert_close(quaternion_to_matrix(q), expected)
    torch.testing.assert_close(quaternion_to_matrix(3.0 * q), expected)


def test_matrix_to_quaternion_inverts_and_has_non_negative_w():
    gen = torch.Generator().manual_seed(0)
    rotations = _random_rotations(500, gen)
    # include the branch-critical cases: rotations by pi about each axis and the identity
    special = torch.diag_embed(
        torch.tensor([[1.0, -1, -1], [-1, 1, -1], [-1, -1, 1], [1, 1, 1]], dtype=torch.float64)
    )
    rotations = torch.cat([rotations, special])
    quats = matrix_to_quaternion(rotations)
    assert (quats[:, 3] >= 0).all()
    torch.testing.assert_close(quats.norm(dim=-1), torch.ones(len(quats), dtype=torch.float64))
    torch.testing.assert_close(quaternion_to_matrix(quats), rotations, atol=1e-10, rtol=0)


def test_intrinsics_from_field_of_view_hand_computed():
    enc = torch.zeros(1, 1, 9)
    enc[..., 6] = 1.0
    enc[..., 7] = 2 * math.atan(0.5)  # fy = (H/2) / 0.5 = H
    enc[..., 8] = math.pi / 2  # fx = W/2
    extrinsics, intrinsics = pose_encoding_to_extri_intri(enc, (42, 70))
    torch.testing.assert_close(extrinsics[0, 0], torch.eye(3, 4))
    expected = torch.tensor([[35.0, 0.0, 35.0], [0.0, 42.0, 21.0], [0.0, 0.0, 1.0]])
    torch.testing.assert_close(intrinsics[0, 0], expected)


def test_round_trip_on_random_cameras():
    gen = torch.Generator().manual_seed(1)
    batch, frames, hw = 3, 4, (154, 518)
    rotations = _random_rotations(batch * frames, gen).reshape(batch, frames, 3, 3)
    translations = torch.randn(batch, frames, 3, 1, generator=gen, dtype=torch.float64)
    extrinsics = torch.cat([rotations, translations], dim=-1)
    focal = 100 + 400 * torch.rand(batch, frames, 2, generator=gen, dtype=torch.float64)
    intrinsics = torch.zeros(batch, frames, 3, 3, dtype=torch.float64)
    intrinsics[..., 0, 0], intrinsics[..., 1, 1] = focal[..., 0], focal[..., 1]
    intrinsics[..., 0, 2], intrinsics[..., 1, 2], intrinsics[..., 2, 2] = hw[1] / 2, hw[0] / 2, 1.0

    enc = extri_intri_to_pose_encoding(extrinsics, intrinsics, hw)
    assert enc.shape == (batch, frames, 9)
    back_e, back_k = pose_encoding_to_extri_intri(enc, hw)
    torch.testing.assert_close(back_e, extrinsics, atol=1e-10, rtol=0)
    torch.testing.assert_close(back_k, intrinsics, atol=1e-8, rtol=0)
    torch.testing.assert_close(extri_intri_to_pose_encoding(back_e, back_k, hw), enc, atol=1e-10, rtol=0)


@pytest.mark.parametrize("prefix", ["", "b.", "c."])
def test_matches_reference_derived_cameras(prefix):
    ref = load_file(str(DATA / "tiny-reference.safetensors"))
    enc = ref[prefix + "output.pose_enc"]
    hw = tuple(ref[prefix + "input.images"].shape[-2:])
    extrinsics, intrinsics = pose_encoding_to_extri_intri(enc, hw)
    torch.testing.assert_close(extrinsics, ref[prefix + "derived.extrinsic_w2c"], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(intrinsics, ref[prefix + "derived.intrinsic"], atol=1e-5, rtol=1e-4)
    # the network quaternion is not unit: re-encoding normalises it but keeps the rotation
    again = extri_intri_to_pose_encoding(extrinsics, intrinsics, hw)
    torch.testing.assert_close(again[..., 7:], enc[..., 7:], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(again[..., :3], enc[..., :3])
    quat = enc[..., 3:7] / enc[..., 3:7].norm(dim=-1, keepdim=True)
    quat = torch.where(quat[..., 3:] < 0, -quat, quat)
    torch.testing.assert_close(again[..., 3:7], quat, atol=1e-5, rtol=1e-4)


def test_unknown_encoding_type_is_rejected():
    with pytest.raises(ConfigError, match="pose encoding type"):
        pose_encoding_to_extri_intri(torch.zeros(1, 9), (14, 14), pose_encoding_type="relT_quaR")
