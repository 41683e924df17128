"""``data.loss_scale``: the photometric loss at a multiple of the network's input size."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from gpa_adapt.adapt import GPAModule
from gpa_adapt.adapt.module import upsample_map
from gpa_adapt.adapt.run import SequenceCache, build_datamodule
from gpa_adapt.backbone import VGGTConfig, build_vggt
from gpa_adapt.errors import ConfigError, DataError
from gpa_adapt.geometry.intrinsics import resize_intrinsics
from gpa_adapt.losses import LossOutput
from gpa_adapt.recipe import load_recipe


def _module(scale: int) -> GPAModule:
    torch.manual_seed(0)
    network = build_vggt(VGGTConfig.preset("tiny").with_heads(["camera", "depth"]))
    return GPAModule.from_backbone(network, "tiny", **{"data.loss_scale": scale})


class _Spy(torch.nn.Module):
    """A loss that records what it is given."""

    requires = ()

    def __init__(self) -> None:
        super().__init__()
        self.seen: dict = {}

    def forward(self, batch):
        self.seen = batch
        return LossOutput(total=batch["depth"].mean(), parts={})


def _window(h: int = 56, w: int = 112):
    g = torch.Generator().manual_seed(3)
    images = torch.rand(1, 3, 3, h, w, generator=g)
    K = torch.tensor([[[80.0, 0.0, 55.5], [0.0, 80.0, 27.5], [0.0, 0.0, 1.0]]])
    return {"images": images, "intrinsics": K}


def test_network_sees_area_downsampled_frames_and_the_loss_the_full_size():
    module, spy = _module(2), _Spy()
    module.loss_fn = spy
    calls = []
    forward = module.forward

    def recording(images, intrinsics=None):
        calls.append((images, intrinsics))
        return forward(images, intrinsics)

    module.forward = recording
    batch = _window()
    module._loss(batch)

    net_images, net_K = calls[0]
    expected = F.interpolate(batch["images"][0], size=(28, 56), mode="area")
    assert net_images.shape == (1, 3, 3, 28, 56)
    torch.testing.assert_close(net_images[0], expected)
    torch.testing.assert_close(net_K, resize_intrinsics(batch["intrinsics"], (56, 112), (28, 56)))
    assert spy.seen["images"].shape == (1, 3, 3, 56, 112)
    assert spy.seen["depth"].shape == spy.seen["conf"].shape == (1, 3, 56, 112)
    torch.testing.assert_close(spy.seen["intrinsics"], batch["intrinsics"])
    # the predicted K follows the depth to the loss's pixels
    with torch.no_grad():
        small = forward(net_images, net_K)
    torch.testing.assert_close(
        spy.seen["pred_intrinsics"], resize_intrinsics(small.intrinsics, (28, 56), (56, 112))
    )
    torch.testing.assert_close(spy.seen["depth"], upsample_map(small.depth, (56, 112)))


def test_scale_one_hands_the_batch_through_unchanged():
    module, spy = _module(1), _Spy()
    module.loss_fn = spy
    batch = _window(28, 56)
    module._loss(batch)
    assert spy.seen["images"].shape == (1, 3, 3, 28, 56)
    with torch.no_grad():
        out = module(batch["images"], batch["intrinsics"])
    torch.testing.assert_close(spy.seen["depth"], out.depth)
    torch.testing.assert_close(spy.seen["pred_intrinsics"], out.intrinsics)


def test_upsampled_maps_keep_constants_and_block_means():
    values = torch.full((2, 3, 4, 6), 2.5)
    torch.testing.assert_close(upsample_map(values, (8, 12)), torch.full((2, 3, 8, 12), 2.5))
    ramp = torch.arange(24.0).reshape(1, 1, 4, 6)
    up = upsample_map(ramp, (8, 12))
    torch.testing.assert_close(F.avg_pool2d(up[0], 2)[0, 1:-1, 1:-1], ramp[0, 0, 1:-1, 1:-1])
    assert upsample_map(ramp, (4, 6)) is ramp


def test_sizes_that_are_not_a_multiple_are_a_clear_error():
    module = _module(2)
    with pytest.raises(DataError, match=r"data.loss_scale=2 .*57x112"):
        module._loss(_window(57, 112))


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["data.loss_scale=0"], r"data.loss_scale.*positive integer"),
        (["data.loss_scale=1.5"], r"data.loss_scale.*Integer"),
        (["data.loss_scale=2", "data.resize=keep_aspect"], r"data.loss_scale.*explicit \[H, W\]"),
    ],
)
def test_bad_loss_scales_name_the_key(overrides, message):
    with pytest.raises(ConfigError, match=message):
        load_recipe("tiny", overrides)


def test_training_windows_are_loaded_at_the_loss_size():
    spec = "synth:clear?route=curves&frames=12&seed=3&size=56x112"
    recipe = load_recipe("tiny", [f"data.train=[{spec}]", "data.resize=[28,56]", "data.loss_scale=2"])
    datamodule = build_datamodule(recipe, SequenceCache())
    datamodule.setup("fit")
    batch = next(iter(datamodule.train_dataloader()))
    assert tuple(batch["images"].shape[-2:]) == (56, 112)
    # the intrinsics are those of the loaded (loss-size) pixels: the rendered K itself at 56x112
    rendered = SequenceCache()(spec)
    torch.testing.assert_close(batch["intrinsics"][0].double(), rendered.K.double(), rtol=1e-5, atol=1e-4)


def test_the_memory_plan_counts_the_loss_at_its_own_size():
    from gpa_adapt.plan_activations import loss_activation_bytes
    from gpa_adapt.plan_fit import plan_recipe, recipe_loss_shape

    overrides = ["data.resize=[28,56]", "trainer.precision=32-true"]
    one = plan_recipe(load_recipe("tiny", overrides), device="cpu")
    recipe = load_recipe("tiny", [*overrides, "data.loss_scale=2"])
    two = plan_recipe(recipe, device="cpu")
    shape = recipe_loss_shape(recipe, recipe.data.window)
    expected = loss_activation_bytes(recipe.data.window, shape.pairs, shape.group_cells, (56, 112), 1)
    assert two.breakdown["loss"] == expected
    assert 3.5 < two.breakdown["loss"] / one.breakdown["loss"] < 4.5
    network = {k for k in one.breakdown if k not in ("loss", "time-reversed pass")}
    assert {k: two.breakdown[k] for k in network} == {k: one.breakdown[k] for k in network}


def test_downsample_window_is_the_identity_at_scale_one_and_area_averages_otherwise():
    from gpa_adapt.adapt.module import downsample_window

    batch = _window()
    same = downsample_window(batch["images"], batch["intrinsics"], 1)
    assert same[0] is batch["images"] and same[1] is batch["intrinsics"]
    small, K = downsample_window(batch["images"], batch["intrinsics"], 2)
    torch.testing.assert_close(small[0, 1, :, 3, 5], batch["images"][0, 1, :, 6:8, 10:12].mean(dim=(-2, -1)))
    torch.testing.assert_close(K[0, 0, 2], torch.tensor((55.5 + 0.5) / 2 - 0.5))
