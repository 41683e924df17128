"""The chunked, indexed photometric error: same values as the plain formula, correct gradients."""

from __future__ import annotations

import pytest
import torch

from gpa_adapt.errors import ConfigError
from gpa_adapt.losses import GPALoss, photometric_error, ssim_dissimilarity


def reference(a: torch.Tensor, b: torch.Tensor, ssim_weight: float = 0.85) -> torch.Tensor:
    """The photometric error written directly with autograd ops."""
    l1 = (a - b).abs().mean(dim=-3)
    if ssim_weight == 0:
        return l1
    return ssim_weight * ssim_dissimilarity(a, b).mean(dim=-3) + (1 - ssim_weight) * l1


def images(*shape: int, seed: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("ssim_weight", [0.85, 0.0, 1.0])
@pytest.mark.parametrize("chunk", [None, 0, 1, 3])
def test_values_identical_and_gradients_match_autograd(
    dtype: torch.dtype, ssim_weight: float, chunk: int | None
) -> None:
    a = images(2, 5, 3, 7, 9, seed=0, dtype=dtype)
    b = (a + 0.3 * images(2, 5, 3, 7, 9, seed=1, dtype=dtype)).clamp(0, 1)
    a_ref, b_ref = a.clone().requires_grad_(), b.clone().requires_grad_()
    a_new, b_new = a.clone().requires_grad_(), b.clone().requires_grad_()
    expected = reference(a_ref, b_ref, ssim_weight)
    got = photometric_error(a_new, b_new, ssim_weight, chunk_size=chunk)
    assert torch.equal(got, expected)  # bit for bit: same operations in the same order
    upstream = images(*expected.shape, seed=2, dtype=dtype)
    expected.backward(upstream)
    got.backward(upstream)
    tol = {"atol": 1e-5, "rtol": 1e-4} if dtype == torch.float32 else {"atol": 1e-12, "rtol": 1e-10}
    torch.testing.assert_close(a_new.grad, a_ref.grad, **tol)
    torch.testing.assert_close(b_new.grad, b_ref.grad, **tol)


def test_indexed_rows_equal_gathered_copies() -> None:
    frames = images(4, 3, 6, 8, seed=3).requires_grad_()
    warped = images(2, 6, 3, 6, 8, seed=4).requires_grad_()
    target = torch.tensor([[0, 0, 1, 2, 3, 3], [1, 2, 2, 0, 3, 1]])
    source = torch.tensor([[1, 2, 0, 3, 0, 1], [2, 3, 1, 0, 1, 2]])
    expected = reference(frames[target], warped)
    got = photometric_error(frames, warped, a_index=target, chunk_size=2)
    assert got.shape == (2, 6, 6, 8) and torch.equal(got, expected)
    grads = torch.autograd.grad(expected.sum(), (frames, warped))
    torch.testing.assert_close(torch.autograd.grad(got.sum(), (frames, warped)), grads)
    both = photometric_error(frames, frames, a_index=target, b_index=source, chunk_size=4)
    assert torch.equal(both, reference(frames[target], frames[source]))


def test_gradcheck_through_index_and_chunks() -> None:
    x = images(3, 3, 5, 6, seed=5).requires_grad_()
    y = images(3, 3, 5, 6, seed=6).requires_grad_()
    index = torch.tensor([0, 0, 2])
    assert torch.autograd.gradcheck(lambda f, w: photometric_error(f, w, a_index=index, chunk_size=2), (x, y))


def window(frames: int = 4, height: int = 12, width: int = 20) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(7)
    poses = torch.eye(4).repeat(1, frames, 1, 1)
    poses[0, :, 2, 3] = 0.3 * torch.arange(frames)
    poses[0, :, 0, 3] = 0.05 * torch.arange(frames)
    focal = 0.6 * width
    K = torch.tensor([[[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]]])
    return {
        "images": torch.rand(1, frames, 3, height, width, generator=g),
        "depth": (4.0 + 6.0 * torch.rand(1, frames, height, width, generator=g)).requires_grad_(True),
        "poses": poses,
        "intrinsics": K,
    }


def test_pair_chunk_does_not_change_the_loss() -> None:
    batch = window()
    results = []
    for chunk in (0, 1, 5):
        batch["depth"].grad = None
        loss = GPALoss.from_config({"terms": {"automask": {"noise": 0.0}}, "pair_chunk": chunk})
        total = loss(batch).total
        total.backward()
        results.append((total.detach(), batch["depth"].grad.clone()))
    for total, grad in results[1:]:
        assert torch.equal(total, results[0][0])
        torch.testing.assert_close(grad, results[0][1], atol=1e-7, rtol=1e-5)


@pytest.mark.parametrize("bad", [-1, 1.5, "4", True])
def test_bad_pair_chunk_is_rejected(bad: object) -> None:
    with pytest.raises(ConfigError, match="pair_chunk"):
        GPALoss(pair_chunk=bad)  # type: ignore[arg-type]
