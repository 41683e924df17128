"""SE(3), quaternion, intrinsics and projection helpers against kornia, OpenCV and hand cases."""

from __future__ import annotations

import math

import cv2
import kornia
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from gpa_adapt.geometry import (
    backproject,
    crop_intrinsics,
    flip_intrinsics,
    grid_to_pixels,
    make_se3,
    matrix_to_quaternion,
    pixel_grid,
    pixels_to_grid,
    project,
    quaternion_to_matrix,
    relative_pose,
    resize_intrinsics,
    rotation_angle,
    scale_intrinsics,
    se3_inverse,
    so3_exp,
    so3_log,
)


def random_rotations(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    return kornia.geometry.conversions.quaternion_to_rotation_matrix(q / q.norm(dim=-1, keepdim=True))


def random_poses(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed + 1)
    return make_se3(random_rotations(n, seed), torch.randn(n, 3, generator=g, dtype=torch.float64))


class TestQuaternions:
    def test_wxyz_matches_kornia(self) -> None:
        g = torch.Generator().manual_seed(0)
        q = torch.randn(64, 4, generator=g, dtype=torch.float64)
        q = q / q.norm(dim=-1, keepdim=True)
        expected = kornia.geometry.conversions.quaternion_to_rotation_matrix(q)
        torch.testing.assert_close(quaternion_to_matrix(q, order="wxyz"), expected)

    def test_xyzw_is_the_rolled_order(self) -> None:
        g = torch.Generator().manual_seed(1)
        q_wxyz = torch.randn(16, 4, generator=g, dtype=torch.float64)
        q_xyzw = q_wxyz[:, [1, 2, 3, 0]]
        torch.testing.assert_close(
            quaternion_to_matrix(q_xyzw, order="xyzw"), quaternion_to_matrix(q_wxyz, "wxyz")
        )

    def test_matrix_to_quaternion_matches_kornia_up_to_sign(self) -> None:
        R = random_rotations(64, 2)
        ours = matrix_to_quaternion(R, order="wxyz")
        theirs = kornia.geometry.conversions.rotation_matrix_to_quaternion(R, eps=0.0)
        theirs = torch.where(theirs[:, :1] < 0, -theirs, theirs)
        torch.testing.assert_close(ours, theirs, atol=1e-9, rtol=0)
        assert (ours[:, 0] >= 0).all()

    @pytest.mark.parametrize("order", ["xyzw", "wxyz"])
    def test_round_trips(self, order: str) -> None:
        R = random_rotations(64, 3)
        torch.testing.assert_close(quaternion_to_matrix(matrix_to_quaternion(R, order), order), R)
        q = matrix_to_quaternion(R, order)
        torch.testing.assert_close(matrix_to_quaternion(quaternion_to_matrix(q, order), order), q)

    def test_near_180_degrees(self) -> None:
        R = so3_exp(torch.tensor([[math.pi - 1e-6, 0.0, 0.0], [0.0, 0.0, math.pi]], dtype=torch.float64))
        torch.testing.assert_close(quaternion_to_matrix(matrix_to_quaternion(R, "wxyz"), "wxyz"), R)

    def test_bad_order_raises(self) -> None:
        with pytest.raises(ValueError, match="order"):
            quaternion_to_matrix(torch.ones(4), order="zyxw")


class TestSE3:
    def test_inverse_and_relative_pose(self) -> None:
        P = random_poses(5, 4)
        eye = torch.eye(4, dtype=torch.float64).expand(5, 4, 4)
        torch.testing.assert_close(se3_inverse(P) @ P, eye)
        torch.testing.assert_close(se3_inverse(P), torch.linalg.inv(P))
        t_idx, s_idx = torch.tensor([0, 1, 4]), torch.tensor([2, 3, 0])
        T = relative_pose(P[None], t_idx, s_idx)[0]
        # The paper's form T_0→s · T_0→t⁻¹ with T_0→i = inv(P_i).
        paper = torch.linalg.inv(P[s_idx]) @ torch.linalg.inv(torch.linalg.inv(P[t_idx]))
        torch.testing.assert_close(T, paper)
        # It takes target-camera points into the source camera: world point agrees.
        x_t = torch.tensor([0.3, -0.2, 4.0, 1.0], dtype=torch.float64)
        for k in range(3):
            x_s = T[k] @ x_t
            torch.testing.assert_close(P[s_idx[k]] @ x_s, P[t_idx[k]] @ x_t)

    def test_so3_exp_log_and_angle_match_kornia(self) -> None:
        g = torch.Generator().manual_seed(5)
        w = torch.randn(32, 3, generator=g, dtype=torch.float64)
        w = w / w.norm(dim=-1, keepdim=True) * torch.linspace(1e-3, 3.0, 32, dtype=torch.float64)[:, None]
        R = so3_exp(w)
        torch.testing.assert_close(R, kornia.geometry.conversions.axis_angle_to_rotation_matrix(w))
        torch.testing.assert_close(so3_log(R), w)
        torch.testing.assert_close(rotation_angle(R), so3_log(R).norm(dim=-1))


def ramp_image(height: int, width: int) -> np.ndarray:
    """Three-channel image whose values are the pixel-centre coordinates (u, v, 0)."""
    v, u = np.meshgrid(np.arange(height, dtype=np.float32), np.arange(width, dtype=np.float32), indexing="ij")
    return np.stack([u, v, np.zeros_like(u)], axis=-1)


class TestIntrinsics:
    K = torch.tensor([[120.0, 0.0, 50.3], [0.0, 110.0, 30.7], [0.0, 0.0, 1.0]], dtype=torch.float64)
    X = torch.tensor([[0.4, -0.1, 3.0], [-0.6, 0.3, 5.0], [0.05, 0.02, 2.0]], dtype=torch.float64)

    def uv(self, K: torch.Tensor) -> torch.Tensor:
        return project(self.X, K)[0]

    def test_resize_agrees_with_opencv_pixel_centres(self) -> None:
        """cv2.resize (INTER_LINEAR) of a coordinate ramp tells where each new pixel came from."""
        height, width, new_h, new_w = 60, 100, 45, 160
        resized = cv2.resize(ramp_image(height, width), (new_w, new_h), interpolation=cv2.INTER_LINEAR)
        K2 = resize_intrinsics(self.K, (height, width), (new_h, new_w))
        uv_old, uv_new = self.uv(self.K), self.uv(K2)
        for (u0, v0), (u1, v1) in zip(uv_old.tolist(), uv_new.tolist()):
            # Sample the ramp at the new position (bilinear): must give the old coordinates.
            x = cv2.getRectSubPix(resized, (1, 1), (u1, v1))[0, 0]
            assert x[0] == pytest.approx(u0, abs=1e-3) and x[1] == pytest.approx(v0, abs=1e-3)

    def test_scale_crop_flip_formulas(self) -> None:
        K2 = scale_intrinsics(self.K, 0.5, 2.0)
        torch.testing.assert_close(self.uv(K2)[:, 0], (self.uv(self.K)[:, 0] + 0.5) * 0.5 - 0.5)
        torch.testing.assert_close(self.uv(K2)[:, 1], (self.uv(self.K)[:, 1] + 0.5) * 2.0 - 0.5)
        K3 = crop_intrinsics(self.K, top=7, left=11)
        torch.testing.assert_close(
            self.uv(K3), self.uv(self.K) - torch.tensor([11.0, 7.0], dtype=torch.float64)
        )
        width = 100
        K4 = flip_intrinsics(self.K, width)
        mirrored = self.X * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
        torch.testing.assert_close(project(mirrored, K4)[0][:, 0], width - 1 - self.uv(self.K)[:, 0])


class TestProjection:
    K = torch.tensor([[80.0, 0.0, 15.5], [0.0, 70.0, 9.5], [0.0, 0.0, 1.0]])

    def test_pixel_grid_layout(self) -> None:
        grid = pixel_grid(3, 4)
        assert grid.shape == (3, 4, 2)
        assert grid[2, 1].tolist() == [1.0, 2.0]

    def test_backproject_matches_kornia_and_round_trips(self) -> None:
        g = torch.Generator().manual_seed(0)
        depth = 1.0 + 5.0 * torch.rand(2, 20, 32, generator=g)
        K = self.K.expand(2, 3, 3)
        points = backproject(depth, K)
        expected = kornia.geometry.depth.depth_to_3d_v2(depth, K)
        torch.testing.assert_close(points, expected)
        uv, z = project(points, K[:, None, None])
        torch.testing.assert_close(uv, pixel_grid(20, 32).expand(2, 20, 32, 2), atol=1e-4, rtol=0)
        torch.testing.assert_close(z, depth)

    def test_identity_grid_sample_is_exact(self) -> None:
        g = torch.Generator().manual_seed(1)
        img = torch.rand(1, 3, 7, 11, generator=g)
        grid = pixels_to_grid(pixel_grid(7, 11), 7, 11)[None]
        out = F.grid_sample(img, grid, mode="bilinear", align_corners=False)
        torch.testing.assert_close(out, img, atol=1e-6, rtol=0)
        torch.testing.assert_close(grid_to_pixels(grid, 7, 11), pixel_grid(7, 11)[None], atol=1e-5, rtol=0)
