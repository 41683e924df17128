"""``loss.blur_sigmas``: the reconstruction also computed on Gaussian-blurred copies of the images.

What is checked: no levels is exactly the paper's loss; each level is the sharp loss of blurred
images (against a blur computed here by hand, not by the library); the total is the mean over the
levels; poses and depth still get gradients; bad values are a ConfigError naming the key; recipes
and overrides reach the loss. Whether the levels help an adaptation is a benchmark question
(``benchmarks/RESULTS.md``), not a test's.
"""

from __future__ import annotations

import math

import pytest
import torch

from gpa_adapt.errors import ConfigError
from gpa_adapt.losses import GPALoss
from gpa_adapt.losses.blur import gaussian_blur
from gpa_adapt.synth import render_sequence


@pytest.fixture(scope="module")
def street() -> dict:
    seq = render_sequence(preset="clear", frames=4, size=(48, 160), seed=0)
    return {
        "images": seq.images[None].float(),
        "depth": seq.depth[None].float(),
        "poses": seq.poses[None].float(),
        "intrinsics": seq.K[None].float(),
    }


def hand_blur(images: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian, reflected borders, radius ceil(3 sigma): ``(N, C, H, W)``."""
    radius = math.ceil(3 * sigma)
    x = torch.arange(-radius, radius + 1, dtype=images.dtype)
    kernel = torch.exp(-(x**2) / (2 * sigma**2))
    kernel = kernel / kernel.sum()
    n, c, h, w = images.shape
    flat = images.reshape(n * c, 1, h, w)
    flat = torch.nn.functional.pad(flat, (radius, radius, 0, 0), mode="reflect")
    flat = torch.nn.functional.conv2d(flat, kernel.view(1, 1, 1, -1))
    flat = torch.nn.functional.pad(flat, (0, 0, radius, radius), mode="reflect")
    flat = torch.nn.functional.conv2d(flat, kernel.view(1, 1, -1, 1))
    return flat.reshape(n, c, h, w)


def test_gaussian_blur_matches_a_hand_written_separable_filter(street: dict) -> None:
    images = street["images"][0]
    for sigma in (1.0, 2.5):
        torch.testing.assert_close(gaussian_blur(images, sigma), hand_blur(images, sigma), atol=1e-5, rtol=0)
    assert gaussian_blur(images, 2.0).std() < images.std()


def test_no_levels_is_the_papers_loss(street: dict) -> None:
    torch.manual_seed(0)  # the auto-mask's tie-breaking noise
    plain = GPALoss()(street)
    torch.manual_seed(0)
    empty = GPALoss(blur_sigmas=[])(street)
    assert plain.total.item() == empty.total.item()
    assert GPALoss.from_config({"blur_sigmas": []}).blur_sigmas == ()
    assert not any(key.startswith("recon_blur") for key in plain.parts)


def test_total_is_the_mean_over_the_sharp_and_blurred_levels(street: dict) -> None:
    sigmas = (2.0, 4.0)
    quiet = {"terms": {"automask": {"noise": 0.0}}}  # no tie-breaking noise: levels compare exactly
    out = GPALoss.from_config({**quiet, "blur_sigmas": list(sigmas)})(street)
    sharp = GPALoss.from_config(quiet)(street)
    levels = [sharp.parts["recon"].item() + 0.05 * sharp.parts["conf"].item()]
    b, s, c, h, w = street["images"].shape
    for sigma in sigmas:
        blurred = hand_blur(street["images"].reshape(b * s, c, h, w), sigma).reshape(b, s, c, h, w)
        level = GPALoss.from_config(quiet)({**street, "images": blurred})
        expected = level.parts["recon"].item()
        assert out.parts[f"recon_blur{sigma:g}"].item() == pytest.approx(expected, rel=1e-4)
        levels.append(level.parts["recon"].item() + 0.05 * level.parts["conf"].item())
    scalar_terms = [name for name, kind in GPALoss().kinds.items() if kind == "scalar"]
    weights = GPALoss().weights
    scalar = sum(weights[k] * sharp.parts[k].item() for k in scalar_terms)  # counted once, sharp
    assert out.total.item() == pytest.approx(sum(levels) / len(levels) + scalar, rel=1e-4)
    assert out.parts["recon"].item() == pytest.approx(sharp.parts["recon"].item(), rel=1e-6)


def test_blurred_levels_pass_gradients_to_depth_and_poses(street: dict) -> None:
    depth = street["depth"].clone().clamp(min=0.5).requires_grad_(True)
    poses = street["poses"].clone()
    poses[0, 2, :3, 3] += 0.2
    poses.requires_grad_(True)
    GPALoss(blur_sigmas=[3.0])({**street, "depth": depth, "poses": poses}).total.backward()
    assert depth.grad is not None and depth.grad.abs().sum() > 0
    assert poses.grad is not None and poses.grad[0, 1:].abs().sum() > 0


@pytest.mark.parametrize("bad", [[0], [-1.0], ["two"], "2", [float("nan")], [True]])
def test_bad_blur_sigmas_name_the_key(bad) -> None:
    with pytest.raises(ConfigError, match=r"loss\.blur_sigmas"):
        GPALoss.from_config({"blur_sigmas": bad})


def test_recipe_override_reaches_the_loss() -> None:
    from gpa_adapt.adapt import GPAModule

    module = GPAModule.from_backbone("demo", "bench", **{"loss.blur_sigmas": "[2, 4]"})
    assert module.loss_fn.blur_sigmas == (2.0, 4.0)
    assert "blur_sigmas=[2.0, 4.0]" in repr(module.loss_fn)


def test_the_memory_plan_counts_every_level():
    from gpa_adapt.plan_fit import plan_recipe, recipe_loss_shape
    from gpa_adapt.recipe import load_recipe

    overrides = ["data.resize=[28,56]", "trainer.precision=32-true"]
    one = plan_recipe(load_recipe("tiny", overrides), device="cpu")
    recipe = load_recipe("tiny", [*overrides, "loss.blur_sigmas=[2,4]"])
    three = plan_recipe(recipe, device="cpu")
    assert recipe_loss_shape(recipe, recipe.data.window).levels == 3
    assert three.breakdown["loss"] == 3 * one.breakdown["loss"]
    network = {k for k in one.breakdown if k not in ("loss", "time-reversed pass")}
    assert {k: three.breakdown[k] for k in network} == {k: one.breakdown[k] for k in network}
