"""The loss on scenes with exact ground truth: GT beats perturbations, poses are recovered.

Two scenes: a tiny analytic textured corridor rendered here in closed form (fast, used for the
optimisation test), and helper D's procedural street (``gpa_adapt.synth.render_sequence``).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gpa_adapt.geometry import inverse_warp_window, make_se3, rotation_angle, se3_inverse, so3_exp, so3_log
from gpa_adapt.losses import GPALoss
from numpy_warp import numpy_inverse_warp

CORRIDOR_PLANES = ((1, 1.5), (0, 4.0), (0, -4.0), (2, 60.0))  # (axis, offset): ground, walls, far wall


def _texture(a: torch.Tensor, b: torch.Tensor, phase: float) -> torch.Tensor:
    return torch.stack(
        [
            0.5
            + 0.2 * torch.sin(1.3 * a + 0.7 * b + phase)
            + 0.15 * torch.sin(3.1 * b - 0.4 * a + 2 * phase),
            0.5 + 0.2 * torch.sin(0.9 * a - 1.7 * b + 1 + phase) + 0.15 * torch.cos(2.3 * a + 0.5 * b),
            0.5 + 0.25 * torch.cos(2.1 * a + 1.1 * b + phase),
        ]
    )


def render_corridor(
    pose: torch.Tensor, K: torch.Tensor, height: int, width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ray-cast a textured corridor (ground y=1.5, walls x=±4, far wall z=60): image (3,H,W), depth (H,W)."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=K.dtype), torch.arange(width, dtype=K.dtype), indexing="ij"
    )
    rays = torch.stack([u, v, torch.ones_like(u)], dim=-1) @ torch.linalg.inv(K).T  # z = 1 in the camera
    direction = rays @ pose[:3, :3].T
    origin = pose[:3, 3]
    depth = torch.full((height, width), torch.inf, dtype=K.dtype)
    plane = torch.full((height, width), -1)
    for k, (axis, offset) in enumerate(CORRIDOR_PLANES):
        lam = (offset - origin[axis]) / direction[..., axis]
        closer = (lam > 0) & (lam < depth)
        depth = torch.where(closer, lam, depth)
        plane = torch.where(closer, k, plane)
    X = origin + depth[..., None] * direction
    colours = [
        _texture(X[..., 0], X[..., 2], 0.0),
        _texture(X[..., 1], X[..., 2], 1.0),
        _texture(X[..., 1], X[..., 2], 2.0),
        _texture(X[..., 0], X[..., 1], 3.0),
    ]
    image = torch.zeros(3, height, width, dtype=K.dtype)
    for k, colour in enumerate(colours):
        image = torch.where(plane == k, colour, image)
    return image.clamp(0, 1), depth


def corridor_window(frames: int, height: int, width: int) -> dict:
    """Constant-twist drive (0.8 m forward, 0.05 m sideways, 1.15° yaw per frame) down the corridor."""
    K = torch.tensor(
        [[width / 2.08, 0, (width - 1) / 2], [0, width / 2.08, (height - 1) / 2], [0, 0, 1]],
        dtype=torch.float64,
    )
    step = make_se3(
        so3_exp(torch.tensor([0.0, 0.02, 0.0], dtype=torch.float64)),
        torch.tensor([0.05, 0.0, 0.8], dtype=torch.float64),
    )
    poses = [torch.eye(4, dtype=torch.float64)]
    for _ in range(frames - 1):
        poses.append(poses[-1] @ step)
    poses = torch.stack(poses)
    images, depth = zip(*(render_corridor(p, K, height, width) for p in poses))
    return {
        "images": torch.stack(images)[None].float(),
        "depth": torch.stack(depth)[None].float(),
        "poses": poses[None].float(),
        "intrinsics": K[None].float(),
    }


@pytest.fixture(scope="module")
def corridor() -> dict:
    return corridor_window(4, 48, 160)


@pytest.fixture(scope="module")
def street() -> dict:
    synth = pytest.importorskip("gpa_adapt.synth")
    seq = synth.render_sequence(preset="clear", frames=4, size=(48, 160), seed=0)
    return {
        "images": seq.images[None],
        "depth": seq.depth[None],
        "poses": seq.poses[None].float(),
        "intrinsics": seq.K[None],
    }


def perturb(
    poses: torch.Tensor,
    frame: int,
    rotation: torch.Tensor | None = None,
    translation: torch.Tensor | None = None,
) -> torch.Tensor:
    out = poses.clone()
    delta = make_se3(
        so3_exp(rotation if rotation is not None else torch.zeros(3)),
        translation if translation is not None else torch.zeros(3),
    )
    out[0, frame] = out[0, frame] @ delta
    return out


@pytest.mark.parametrize("scene", ["corridor", "street"])
def test_library_warp_agrees_with_numpy_warp(scene: str, request: pytest.FixtureRequest) -> None:
    batch = request.getfixturevalue(scene)
    t_idx, s_idx = torch.tensor([0, 3, 1]), torch.tensor([1, 1, 3])
    out = inverse_warp_window(
        batch["images"], batch["depth"], batch["poses"], batch["intrinsics"], t_idx, s_idx
    )
    K = batch["intrinsics"][0].double().numpy()
    for p, (t, s) in enumerate(zip(t_idx.tolist(), s_idx.tolist())):
        T = (torch.linalg.inv(batch["poses"][0, s].double()) @ batch["poses"][0, t].double()).numpy()
        src = batch["images"][0, s].permute(1, 2, 0).numpy()
        warped_np, valid_np = numpy_inverse_warp(src, batch["depth"][0, t].numpy(), K, T)
        valid = out.valid[0, p].numpy()
        # Ours additionally requires a positive sampled source depth (no sky): a subset of numpy's.
        assert not (valid & ~valid_np).any()
        assert valid.sum() >= 0.9 * valid_np.sum() > 0
        ours = out.warped[0, p].permute(1, 2, 0).numpy()
        # cv2.remap interpolates with 1/32-pixel fixed-point weights.
        np.testing.assert_allclose(ours[valid], warped_np[valid], atol=0.02)
        assert np.abs(ours[valid] - warped_np[valid]).mean() < 2e-3


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("kind", ["rotation", "translation", "depth"])
def test_ground_truth_beats_small_perturbations(corridor: dict, seed: int, kind: str) -> None:
    loss = GPALoss()
    gt = loss(corridor).total.item()
    g = torch.Generator().manual_seed(seed)
    direction = torch.randn(3, generator=g)
    direction = direction / direction.norm()
    frame = 1 + seed % 3
    if kind == "rotation":
        batch = {**corridor, "poses": perturb(corridor["poses"], frame, rotation=0.01 * direction)}  # 0.57°
    elif kind == "translation":
        batch = {**corridor, "poses": perturb(corridor["poses"], frame, translation=0.1 * direction)}
    else:
        scale = 1.0 + 0.1 * torch.randn(corridor["depth"].shape, generator=g).clamp(-2, 2)
        batch = {**corridor, "depth": corridor["depth"] * scale}
    assert loss(batch).total.item() > gt * 1.05


@pytest.mark.parametrize("kind", ["rotation", "translation"])
def test_ground_truth_beats_perturbations_on_the_street(street: dict, kind: str) -> None:
    loss = GPALoss()
    gt = loss(street).total.item()
    for seed in range(2):
        g = torch.Generator().manual_seed(10 + seed)
        direction = torch.randn(3, generator=g)
        direction = direction / direction.norm()
        delta = {"rotation": 0.01 * direction} if kind == "rotation" else {"translation": 0.1 * direction}
        perturbed = loss({**street, "poses": perturb(street["poses"], 2, **delta)}).total.item()
        assert perturbed > gt * 1.02, (kind, seed, gt, perturbed)


def relative_pose_errors(estimate: torch.Tensor, truth: torch.Tensor) -> tuple[float, float]:
    """Max rotation (degrees) and translation (m) error of poses relative to frame 0."""
    E = se3_inverse(estimate.double()) @ truth.double()
    return float(rotation_angle(E[:, :3, :3]).max()) * 180 / np.pi, float(E[:, :3, 3].norm(dim=-1).max())


def recover_poses(batch: dict, steps: int, seed: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """Optimise free per-frame poses (frames 1..S-1) with GPALoss alone, GT depth given."""
    truth = batch["poses"][0]
    frames = truth.shape[0]
    g = torch.Generator().manual_seed(seed)
    rotation = (so3_log(truth[1:, :3, :3]) + 0.015 * torch.randn(frames - 1, 3, generator=g)).requires_grad_(
        True
    )
    translation = (truth[1:, :3, 3] + 0.1 * torch.randn(frames - 1, 3, generator=g)).requires_grad_(True)

    def poses() -> torch.Tensor:
        return torch.cat([torch.eye(4)[None], make_se3(so3_exp(rotation), translation)])

    before = relative_pose_errors(poses().detach(), truth)
    loss = GPALoss()
    optimiser = torch.optim.Adam([{"params": [rotation], "lr": 2e-3}, {"params": [translation], "lr": 1e-2}])
    for _ in range(steps):
        optimiser.zero_grad()
        loss({**batch, "poses": poses()[None]}).total.backward()
        optimiser.step()
    return before, relative_pose_errors(poses().detach(), truth)


def test_oracle_pose_recovery_fast() -> None:
    batch = corridor_window(3, 32, 104)
    before, after = recover_poses(batch, steps=80, seed=0)
    print(
        f"\noracle (3 frames, 32x104, 80 steps): rot {before[0]:.3f}° -> {after[0]:.3f}°, "
        f"trans {before[1]:.4f} m -> {after[1]:.4f} m"
    )
    assert before[0] > 0.8 and before[1] > 0.05
    assert after[0] < 0.25 * before[0] and after[1] < 0.25 * before[1]


@pytest.mark.slow
def test_oracle_pose_recovery_full_size() -> None:
    batch = corridor_window(4, 64, 208)
    before, after = recover_poses(batch, steps=100, seed=1)
    print(
        f"\noracle (4 frames, 64x208, 100 steps): rot {before[0]:.3f}° -> {after[0]:.3f}°, "
        f"trans {before[1]:.4f} m -> {after[1]:.4f} m"
    )
    assert after[0] < 0.1 and after[1] < 0.01
