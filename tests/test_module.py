"""GPAModule: construction per recipe, trainable set, skipped steps, schedule, export."""

from __future__ import annotations

import json
import math

import pytest
import torch

from gpa_adapt.adapt import GPAModule, match_parameters, warmup_cosine
from gpa_adapt.backbone import VGGTConfig, build_vggt, load_backbone
from gpa_adapt.errors import CheckpointError, ConfigError
from gpa_adapt.losses import LossOutput
from gpa_adapt.recipe import INIT_MODES

TRAIN_PREFIXES = ("aggregator.frame_blocks.", "aggregator.global_blocks.", "camera_head.", "depth_head.")


def _network(seed: int = 0, perturb: bool = False):
    torch.manual_seed(seed)
    network = build_vggt(VGGTConfig.preset("tiny").with_heads(["camera", "depth"]))
    if perturb:  # every tensor now differs from what the constructor draws (ones, zeros, ...)
        with torch.no_grad():
            for param in network.parameters():
                param.add_(0.01 * torch.randn_like(param) + 0.01)
    return network


def _window(frames: int = 3):
    g = torch.Generator().manual_seed(3)
    images = torch.rand(1, frames, 3, 28, 56, generator=g)
    K = torch.tensor([[[40.0, 0.0, 27.5], [0.0, 40.0, 13.5], [0.0, 0.0, 1.0]]])
    return {"images": images, "intrinsics": K}


@pytest.mark.parametrize("init", sorted(INIT_MODES))
def test_from_backbone_reinitialises_exactly_the_table2_modules(init):
    network = _network(perturb=True)
    before = {k: v.clone() for k, v in network.state_dict().items()}
    module = GPAModule.from_backbone(network, "tiny", **{"backbone.init": init})
    prefixes = tuple(p + "." for p in INIT_MODES[init])
    after = module.model.state_dict()
    for name, value in after.items():
        fresh = name.startswith(prefixes) or name in INIT_MODES[init]
        assert torch.equal(value, before[name]) != fresh, name


@pytest.mark.parametrize(
    ("train", "freeze"),
    [
        (["aggregator.frame_blocks.*", "aggregator.global_blocks.*", "camera_head", "depth_head"], []),
        (["camera_head", "depth_head"], []),
        (["aggregator.global_blocks.*", "depth_head"], ["aggregator.global_blocks.0"]),
    ],
)
def test_exactly_the_named_parameters_require_grad(train, freeze):
    module = GPAModule.from_backbone(_network(), "tiny", **{"freeze.train": train, "freeze.freeze": freeze})
    names = [n for n, _ in module.model.named_parameters()]
    expected = {
        n
        for n in names
        if any(n.startswith(p.rstrip("*").rstrip(".") + ".") for p in train)
        and not any(n.startswith(p + ".") for p in freeze)
    }
    assert {n for n, p in module.model.named_parameters() if p.requires_grad} == expected
    module.train()
    patch_embed = module.model.aggregator.patch_embed
    assert not patch_embed.training  # frozen modules stay in eval mode
    assert module.model.camera_head.training == any(n.startswith("camera_head.") for n in expected)


def test_pattern_matching_nothing_is_an_error():
    with pytest.raises(ConfigError, match=r"freeze\.train.*'camera_haed'.*did you mean 'camera_head'"):
        GPAModule.from_backbone(_network(), "tiny", **{"freeze.train": ["camera_haed"]})
    assert match_parameters(["a.b.c", "a.d"], ["a.b"], "x") == {"a.b.c"}


def test_training_step_backpropagates_and_frozen_parameters_get_no_gradient():
    module = GPAModule.from_backbone(_network(), "tiny", **{"freeze.train": ["camera_head", "depth_head"]})
    module.log = lambda *args, **kwargs: None
    module.train()
    loss = module.training_step(_window(), 0)
    assert torch.isfinite(loss)
    loss.backward()
    grads = {n: p.grad for n, p in module.model.named_parameters()}
    assert all(grads[n] is None for n in grads if n.startswith("aggregator."))
    assert any(
        grads[n] is not None and grads[n].abs().sum() > 0 for n in grads if n.startswith("depth_head.")
    )


class _NaNLoss(torch.nn.Module):
    terms = torch.nn.ModuleDict()

    def forward(self, batch):
        return LossOutput(total=batch["depth"].mean() * float("nan"), parts={})


def test_non_finite_loss_is_skipped_and_counted(monkeypatch):
    module = GPAModule.from_backbone(_network(), "tiny")
    monkeypatch.setattr(module, "log", lambda *a, **k: None)
    module.loss_fn = _NaNLoss()
    assert module.training_step(_window(), 0) is None
    assert module.training_step(_window(), 1) is None
    assert module.skipped_steps == 2
    state = {}
    module.on_save_checkpoint(state)
    restored = GPAModule.from_backbone(_network(), "tiny")
    restored.on_load_checkpoint(state)
    assert restored.skipped_steps == 2


def test_predict_window_gives_frame0_identity_and_metric_depth():
    module = GPAModule.from_backbone(_network(), "tiny")
    batch = _window(4)
    pred = module.predict_window(batch["images"][0], batch["intrinsics"][0])
    assert pred.poses.shape == (4, 4, 4)
    assert torch.allclose(pred.poses[0], torch.eye(4, dtype=pred.poses.dtype), atol=1e-6)
    assert pred.depth.shape == (4, 28, 56)
    assert pred.depth.min() >= 0.1 - 1e-5 and pred.depth.max() <= 100.0 + 1e-3
    assert module.predict_window(batch["images"][0]).intrinsics is None


def test_warmup_then_cosine_schedule():
    assert warmup_cosine(0, 4, 14, 0.1) == pytest.approx(1 / 5)
    assert warmup_cosine(3, 4, 14, 0.1) == pytest.approx(4 / 5)
    assert warmup_cosine(4, 4, 14, 0.1) == pytest.approx(1.0)
    assert warmup_cosine(9, 4, 14, 0.1) == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi / 2)))
    assert warmup_cosine(14, 4, 14, 0.1) == pytest.approx(0.1)


def test_optimizer_groups_follow_the_recipe():
    module = GPAModule.from_backbone(_network(), "tiny", **{"optim.lr": 1e-3})
    config = module.configure_optimizers()
    groups = {g["name"]: g for g in config["optimizer"].param_groups}
    assert groups["group0"]["initial_lr"] == pytest.approx(1e-4)  # aggregator.* at lr_scale 0.1 (base recipe)
    assert groups["fresh"]["initial_lr"] == pytest.approx(1e-3)  # tiny re-draws the heads
    trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
    assert sum(p.numel() for g in groups.values() for p in g["params"]) == trainable


def test_export_round_trips_and_refuses_to_overwrite(tmp_path):
    module = GPAModule.from_backbone(_network(), "tiny")
    path = module.export(tmp_path / "adapted.safetensors")
    loaded = load_backbone(path)
    ours = module.model.state_dict()
    assert set(loaded.state_dict()) == set(ours)
    assert all(torch.equal(loaded.state_dict()[k], ours[k]) for k in ours)
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as handle:
        metadata = handle.metadata()
    assert json.loads(metadata["gpa_adapt.config"]) == module.model.config.to_dict()
    assert json.loads(metadata["gpa_adapt.recipe"])["backbone"]["source"] == "preset:tiny"
    with pytest.raises(CheckpointError, match="already exists"):
        module.export(path)
    module.export(path, overwrite=True)
    assert [p.name for p in tmp_path.iterdir()] == ["adapted.safetensors"]
    again = GPAModule.from_exported(path)
    assert again.recipe == module.recipe
    assert all(torch.equal(again.model.state_dict()[k], ours[k]) for k in ours)


def test_groups_naming_only_frozen_parameters_are_not_an_error():
    module = GPAModule.from_backbone(
        _network(), "tiny", **{"freeze.train": ["camera_head", "depth_head"], "backbone.init": "full"}
    )
    groups = module.configure_optimizers()["optimizer"].param_groups
    assert [g["name"] for g in groups] == ["default"]


def test_non_finite_gradient_skips_the_optimizer_step():
    module = GPAModule.from_backbone(_network(), "tiny")
    params = [p for p in module.model.parameters() if p.requires_grad]
    for param in params:
        param.grad = torch.zeros_like(param)
    params[0].grad[0] = float("nan")
    module.on_before_optimizer_step(None)
    assert all(p.grad is None for p in params) and module.skipped_steps == 1
    params[1].grad = torch.ones_like(params[1])
    module.on_before_optimizer_step(None)
    assert params[1].grad is not None and module.skipped_steps == 1


def test_fresh_parameters_get_their_own_rate_and_warm_up_alone():
    module = GPAModule.from_backbone(
        _network(),
        "tiny",
        **{
            "backbone.init": "heads",
            "optim.lr": 1e-3,
            "optim.warmup_steps": 0,
            "optim.fresh_lr_scale": 10.0,
            "optim.fresh_warmup_steps": 3,
        },
    )
    config = module.configure_optimizers()
    optimizer, scheduler = config["optimizer"], config["lr_scheduler"]["scheduler"]
    groups = {g["name"]: g for g in optimizer.param_groups}
    fresh = {id(p) for p in groups["fresh"]["params"]}
    names = {n for n, p in module.model.named_parameters() if id(p) in fresh}
    params = dict(module.model.named_parameters())
    assert names == {n for n in module.reinitialised if params[n].requires_grad}
    assert all(n.startswith(("camera_head.", "depth_head.")) for n in names)
    assert groups["fresh"]["initial_lr"] == pytest.approx(1e-2)
    for step in range(5):
        lrs = {g["name"]: g["lr"] for g in optimizer.param_groups}
        assert lrs["fresh"] > 0
        others = [v for k, v in lrs.items() if k != "fresh"]
        assert others and all((v == 0) == (step < 3) for v in others), (step, lrs)
        optimizer.step()
        scheduler.step()
