"""Batched inverse warping: exact hand cases, validity mask, batching and gradients."""

from __future__ import annotations

import torch

from gpa_adapt.geometry import inverse_warp, inverse_warp_window, make_se3, so3_exp

H, W = 12, 20
K = torch.tensor([[100.0, 0.0, 9.5], [0.0, 100.0, 5.5], [0.0, 0.0, 1.0]], dtype=torch.float64)


def translation(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> torch.Tensor:
    return make_se3(torch.eye(3, dtype=torch.float64), torch.tensor([x, y, z], dtype=torch.float64))


def random_images(n: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(n, 3, H, W, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def test_identity_warp_reproduces_the_image() -> None:
    img = random_images(1)
    depth = torch.full((1, H, W), 7.0, dtype=torch.float64)
    out = inverse_warp(img, depth, depth, translation()[None], K[None])
    torch.testing.assert_close(out.warped, img, atol=1e-9, rtol=0)
    assert out.valid.all()
    torch.testing.assert_close(out.computed_depth, depth)
    torch.testing.assert_close(out.sampled_depth, depth)


def test_lateral_translation_of_a_plane_is_an_integer_shift() -> None:
    """Plane at Z=10, source 0.2 m to the right: target pixel u sees source pixel u - 2."""
    img = random_images(1, seed=1)
    depth = torch.full((1, H, W), 10.0, dtype=torch.float64)
    P_t, P_s = translation(), translation(x=0.2)
    T = torch.linalg.inv(P_s) @ P_t
    out = inverse_warp(img, depth * 1.5, depth, T[None], K[None])
    torch.testing.assert_close(out.warped[..., 2:], img[..., :-2], atol=1e-9, rtol=0)
    assert not out.valid[..., :2].any() and out.valid[..., 2:].all()
    torch.testing.assert_close(out.computed_depth, depth)
    torch.testing.assert_close(out.sampled_depth, depth * 1.5)


def test_forward_motion_changes_the_computed_depth() -> None:
    """Source 2 m ahead: target points at Z=10 lie at z=8 in the source camera, scaled about (cx, cy)."""
    img = random_images(1, seed=2)
    depth = torch.full((1, H, W), 10.0, dtype=torch.float64)
    T = torch.linalg.inv(translation(z=2.0))[None]
    out = inverse_warp(img, depth, depth, T, K[None])
    torch.testing.assert_close(out.computed_depth, torch.full_like(depth, 8.0))
    # Pixel (u, v) projects to (cx + (u - cx) * 10/8, cy + (v - cy) * 10/8).
    u_src = 9.5 + (torch.arange(W, dtype=torch.float64) - 9.5) * 1.25
    expected_inside = (u_src >= 0) & (u_src <= W - 1)
    assert torch.equal(out.valid[0, 5], expected_inside)


def test_points_behind_the_source_camera_are_invalid() -> None:
    img = random_images(1, seed=3)
    depth = torch.full((1, H, W), 5.0, dtype=torch.float64)
    T = torch.linalg.inv(translation(z=6.0))[None]  # source camera beyond the plane
    out = inverse_warp(img, depth, depth, T, K[None])
    assert not out.valid.any()
    assert (out.computed_depth < 0).all()


def test_zero_depth_is_invalid_in_target_and_source() -> None:
    img = random_images(1, seed=4)
    depth_t = torch.full((1, H, W), 5.0, dtype=torch.float64)
    depth_t[:, :, :3] = 0.0
    depth_s = torch.full((1, H, W), 5.0, dtype=torch.float64)
    depth_s[:, :4] = 0.0
    out = inverse_warp(img, depth_s, depth_t, translation()[None], K[None])
    assert not out.valid[..., :3].any()
    assert not out.valid[:, :4].any()
    assert out.valid[:, 5:, 4:].all()


def test_window_warp_equals_per_pair_warps() -> None:
    g = torch.Generator().manual_seed(5)
    B, S = 2, 4
    images = torch.rand(B, S, 3, H, W, generator=g, dtype=torch.float64)
    depth = 4.0 + 4.0 * torch.rand(B, S, H, W, generator=g, dtype=torch.float64)
    w = 0.02 * torch.randn(B, S, 3, generator=g, dtype=torch.float64)
    t = 0.3 * torch.randn(B, S, 3, generator=g, dtype=torch.float64)
    poses = make_se3(so3_exp(w), t)
    Ks = K.expand(B, S, 3, 3).clone()
    Ks[:, 2, 0, 0] = 90.0  # per-frame intrinsics
    t_idx, s_idx = torch.tensor([0, 0, 2, 3]), torch.tensor([1, 3, 1, 2])
    batched = inverse_warp_window(images, depth, poses, Ks, t_idx, s_idx)
    assert batched.warped.shape == (B, 4, 3, H, W) and batched.valid.shape == (B, 4, H, W)
    for p, (tt, ss) in enumerate(zip(t_idx.tolist(), s_idx.tolist())):
        single = inverse_warp(
            images[:, ss], depth[:, ss], depth[:, tt],
            torch.linalg.inv(poses[:, ss]) @ poses[:, tt], Ks[:, tt], Ks[:, ss],
        )  # fmt: skip
        torch.testing.assert_close(batched.warped[:, p], single.warped)
        torch.testing.assert_close(batched.computed_depth[:, p], single.computed_depth)
        assert torch.equal(batched.valid[:, p], single.valid)


def test_warp_is_differentiable_in_depth_and_pose() -> None:
    g = torch.Generator().manual_seed(6)
    img = torch.rand(1, 3, 6, 8, generator=g, dtype=torch.float64)
    Ks = torch.tensor([[[20.0, 0.0, 3.5], [0.0, 20.0, 2.5], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    depth = 5.0 + torch.rand(1, 6, 8, generator=g, dtype=torch.float64)
    xi = torch.tensor([0.011, -0.007, 0.013, 0.05, -0.03, 0.1], dtype=torch.float64, requires_grad=True)

    def f(d: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        T = make_se3(so3_exp(v[:3]), v[3:])[None]
        out = inverse_warp(img, d, d, T, Ks)
        return out.warped.sum() + out.computed_depth.sum()

    assert torch.autograd.gradcheck(f, (depth.requires_grad_(), xi))


def test_non_finite_projection_is_invalid_and_backward_stays_finite() -> None:
    """An infinite focal length (VGGT FoV 0) must not crash grid_sample or poison the gradient."""
    from gpa_adapt.geometry.warp import inverse_warp

    torch.manual_seed(0)
    image = torch.rand(2, 3, 6, 8, requires_grad=True)
    depth = torch.full((2, 6, 8), 2.0)
    K = torch.tensor([[4.0, 0, 3.5], [0, 4.0, 2.5], [0, 0, 1]]).expand(2, 3, 3).clone()
    K[1, 0, 0] = float("inf")
    T = torch.eye(4).expand(2, 4, 4).clone()
    T[:, 0, 3] = 0.1
    out = inverse_warp(image, depth, depth, T, K)
    assert not out.valid[1].any()
    assert out.valid[0].any()
    (out.warped.sum() + out.sampled_depth.sum()).backward()
    assert torch.isfinite(image.grad).all()
