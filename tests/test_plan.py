"""Memory plan: hand-checkable counts, and predictions against measured CPU peaks (subprocess RSS)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from gpa_adapt.backbone import VGGTConfig, build_vggt
from gpa_adapt.backbone.config import AggregatorConfig, CameraHeadConfig, DinoConfig, DPTHeadConfig
from gpa_adapt.errors import ConfigError
from gpa_adapt.plan import block_activation_bytes, plan_memory

HEADS = ["camera_head*", "depth_head*"]
GLOBAL = ["aggregator.global_blocks.*", *HEADS]

# Forward + backward of one window in a fresh process; prints the peak-RSS (VmHWM) increment over the
# resident size before the step (a warm-up step at a small size first loads the kernels).
MEASURE = r"""
import json, sys
import torch
from gpa_adapt.backbone import VGGTConfig, build_vggt
from gpa_adapt.adapt.params import matches
spec = json.loads(sys.argv[1])
torch.manual_seed(0)
torch.set_num_threads(1)
model = build_vggt(VGGTConfig.from_dict(spec["config"])).train()
for name, p in model.named_parameters():
    p.requires_grad_(p.requires_grad and any(matches(name, pat) for pat in spec["trainable"]))
model.aggregator.gradient_checkpointing = spec["checkpointing"]
def step(frames, h, w):
    out = model(torch.rand(1, frames, 3, h, w))
    (out["depth"].mean() + out["pose_enc"].mean()).backward()
    for p in model.parameters():
        p.grad = None
step(2, 28, 28)
def status(field):  # VmHWM is this exec's peak; ru_maxrss would inherit the parent's
    with open("/proc/self/status") as f:
        return 1024 * int(next(l for l in f if l.startswith(field + ":")).split()[1])
before = status("VmRSS")
step(spec["window"], *spec["image_hw"])
print(json.dumps(status("VmHWM") - before))
"""


def small_config() -> VGGTConfig:
    """Width 96, 4 alternation steps, camera + depth heads: activations of ~100 MB at 4 x 168x168."""
    dpt = DPTHeadConfig(
        dim_in=192, features=32, out_channels=(16, 32, 64, 64), intermediate_layer_idx=(0, 1, 2, 3)
    )
    return VGGTConfig(
        img_size=224,
        embed_dim=96,
        aggregator=AggregatorConfig(
            img_size=224,
            embed_dim=96,
            depth=4,
            num_heads=4,
            patch_embed=DinoConfig(img_size=224, embed_dim=96, depth=2, num_heads=4),
        ),
        camera_head=CameraHeadConfig(dim_in=192, trunk_depth=1, num_heads=4),
        depth_head=dpt,
        point_head=None,
        track_head=None,
    )


def measure_increment(config: VGGTConfig, trainable: list[str], checkpointing: bool, window: int, hw) -> int:
    spec = {
        "config": config.to_dict(),
        "trainable": trainable,
        "checkpointing": checkpointing,
        "window": window,
        "image_hw": list(hw),
    }
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536", OMP_NUM_THREADS="1")
    result = subprocess.run(
        [sys.executable, "-c", MEASURE, json.dumps(spec)],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    return int(result.stdout.strip().splitlines()[-1])


def _predicted_increment(config, trainable, checkpointing, window, hw) -> int:
    plan = plan_memory(
        config, trainable, window=window, image_hw=hw, precision="32-true", checkpointing=checkpointing
    )
    return plan.working_set


@pytest.mark.parametrize(("trainable", "checkpointing"), [(GLOBAL, False), (HEADS, False)])
def test_prediction_matches_measured_peak(trainable, checkpointing):
    config = small_config()
    measured = measure_increment(config, trainable, checkpointing, 4, (168, 168))
    predicted = _predicted_increment(config, trainable, checkpointing, 4, (168, 168))
    assert 0.65 * measured < predicted < 1.35 * measured, (predicted, measured)


@pytest.mark.slow
@pytest.mark.parametrize(("trainable", "checkpointing"), [(GLOBAL, True), (["*"], False), (["*"], True)])
def test_prediction_matches_measured_peak_more(trainable, checkpointing):
    config = small_config()
    measured = measure_increment(config, trainable, checkpointing, 4, (168, 168))
    predicted = _predicted_increment(config, trainable, checkpointing, 4, (168, 168))
    assert 0.65 * measured < predicted < 1.35 * measured, (predicted, measured)


def test_parameter_gradient_and_optimizer_counts():
    config = VGGTConfig.preset("tiny").with_heads(["camera", "depth"])
    model = build_vggt(config)
    total = sum(p.numel() for p in model.parameters())
    camera = sum(p.numel() for p in model.camera_head.parameters())
    plan = plan_memory(config, ["camera_head"], window=2, image_hw=(28, 42), precision="32-true")
    assert plan.total_parameters == total
    assert plan.parameters == 4 * total
    assert plan.trainable_parameters == camera
    assert plan.gradients == 4 * camera
    assert plan.optimizer_state == 8 * camera
    trunk = sum(p.numel() for p in model.camera_head.trunk.parameters())
    minus = plan_memory(config, ["camera_head"], window=2, image_hw=(28, 42), frozen=["camera_head.trunk"])
    assert minus.trainable_parameters == camera - trunk
    sgd = plan_memory(config, ["camera_head"], window=2, image_hw=(28, 42), optimizer="sgd")
    assert sgd.optimizer_state == 0
    fixed = plan.parameters + plan.gradients + plan.optimizer_state
    assert plan.total == fixed + plan.optimizer_step + plan.activations
    assert "trainable parameters" in plan.format() and "optimizer step" in plan.format()
    # CUDA's foreach AdamW: one sqrt(exp_avg_sq) of the whole group; a CPU's single-tensor AdamW:
    # two temporaries of the largest parameter; SGD none
    largest = max(p.numel() for p in model.camera_head.parameters())
    assert plan.optimizer_step == 4 * camera
    cpu = plan_memory(config, ["camera_head"], window=2, image_hw=(28, 42), device="cpu")
    assert cpu.optimizer_step == 2 * 4 * largest and cpu.device == "cpu"
    assert sgd.optimizer_step == 0
    names = sorted(n for n, _ in model.camera_head.named_parameters())
    halves = [[f"camera_head.{n}" for n in names[::2]], [f"camera_head.{n}" for n in names[1::2]]]
    grouped = plan_memory(config, ["camera_head"], window=2, image_hw=(28, 42), optimizer_groups=halves)
    sizes = [sum(dict(model.named_parameters())[n].numel() for n in g) for g in halves]
    assert grouped.optimizer_step == 4 * max(sizes) < plan.optimizer_step


def test_frozen_prefix_and_checkpointing_and_precision():
    config = VGGTConfig.preset("vggt-1b").with_heads(["camera", "depth"])
    kw = {"window": 10, "image_hw": (154, 518)}
    heads = plan_memory(config, HEADS, **kw)
    last = plan_memory(config, ["aggregator.global_blocks.23", *HEADS], **kw)
    full = plan_memory(config, ["*"], **kw)
    assert heads.activations < last.activations < full.activations
    assert not any(k.startswith("aggregator.frame_blocks") for k in heads.breakdown)
    assert "aggregator.frame_blocks.23" not in last.breakdown  # runs before global block 23
    ckpt = plan_memory(config, ["*"], checkpointing=True, **kw)
    assert ckpt.activations < full.activations / 3
    fp32 = plan_memory(config, ["*"], precision="32-true", **kw)
    assert full.activations < fp32.activations


def test_block_table_by_hand():
    # fp32, trainable, QK-norm + RoPE: 21 dim-sized tensors per token (hidden = 4 dim) + logsumexp.
    assert block_activation_bytes(10, 8, 32, 2, qk_norm=True, rope=True, trainable=True, mixed=False) == (
        10 * 4 * (21 * 8 + 2)
    )
    # frozen: x, qkv (3), q, k, out, x2, fc1 out (4) = 12 dim-sized tensors.
    assert block_activation_bytes(10, 8, 32, 2, qk_norm=True, rope=True, trainable=False, mixed=False) == (
        10 * 4 * (12 * 8 + 2)
    )


def test_bad_inputs_name_the_value():
    config = VGGTConfig.preset("tiny")
    with pytest.raises(ConfigError, match=r"'decoder\.\*'"):
        plan_memory(config, ["decoder.*"], window=2, image_hw=(28, 28))
    with pytest.raises(ConfigError, match="precision"):
        plan_memory(config, HEADS, window=2, image_hw=(28, 28), precision="fp8")
    with pytest.raises(ConfigError, match="patch size"):
        plan_memory(config, HEADS, window=2, image_hw=(30, 28))


def _loss_peak(frames: int, anchors: int, hw: tuple[int, int]) -> tuple[int, int]:
    """``(bytes, pairs)``: the CPU allocator's high-water mark of the GPA loss's forward (its
    peak: the backward only frees from there) over tensors made before it, and the window's pairs."""
    from torch.profiler import ProfilerActivity, profile

    from gpa_adapt.losses import GPALoss

    torch.manual_seed(0)
    loss = GPALoss.from_config({"sampling": {"num_anchors": anchors}})
    h, w = hw
    poses = torch.eye(4).repeat(1, frames, 1, 1)
    poses[0, :, 2, 3] = 0.4 * torch.arange(frames)
    batch = {
        "images": torch.rand(1, frames, 3, h, w),
        "depth": (4 + torch.rand(1, frames, h, w)).requires_grad_(),
        "conf": (1 + torch.rand(1, frames, h, w)).requires_grad_(),
        "poses": poses.requires_grad_(),
        "intrinsics": torch.tensor([[0.8 * w, 0, w / 2], [0, 0.8 * w, h / 2], [0, 0, 1.0]])[None],
    }
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        out = loss(batch)
    events = [e for e in prof.profiler.kineto_results.events() if e.name() == "[memory]"]
    alive = peak = 0
    for event in sorted(events, key=lambda e: e.start_ns()):
        alive += event.nbytes()
        peak = max(peak, alive)
    del out
    return peak, loss.pairs(frames).num_pairs


def test_loss_term_matches_the_measured_loss():
    """The loss's calibrated maps (fitted at 154x518 on S = 2..12 with 1..4 anchors) at a window
    outside the fit; and the pairs plan_recipe reads from a recipe's loss."""
    from gpa_adapt.plan import LossShape, loss_activation_bytes
    from gpa_adapt.plan_fit import recipe_loss_shape
    from gpa_adapt.recipe import load_recipe

    torch.set_num_threads(1)
    measured, pairs = _loss_peak(6, 2, (154, 518))
    assert pairs == 2 * 5 + 4 * 2
    shape = LossShape(pairs, 6 * 5)  # six targets, at most five sources each (the anchors)
    planned = loss_activation_bytes(6, shape.pairs, shape.group_cells, (154, 518))
    assert 0.95 * measured < planned < 1.05 * measured, (planned, measured)
    recipe = load_recipe("kitti", ["loss.sampling.num_anchors=2"])
    assert recipe_loss_shape(recipe, 6) == shape
    assert recipe_loss_shape(recipe, 1 + 1) == LossShape(2, 2)  # anchors capped at the window


def test_time_reversed_pass_by_hand():
    """The cycle term's second forward: whole until its depth is dropped, then without the depth
    head next to the loss; its backward fills the gradients while the first pass still waits."""
    from gpa_adapt.plan import LossShape

    config = VGGTConfig.preset("vggt-1b").with_heads(["camera", "depth"])
    kw = {"window": 4, "image_hw": (154, 518), "precision": "32-true", "checkpointing": True}
    kw.update(loss=LossShape(pairs=18, group_cells=12), device="cpu")  # a CPU's small optimizer step
    once = plan_memory(config, GLOBAL, **kw)
    twice = plan_memory(config, GLOBAL, reverse_pass=True, **kw)
    first = sum(v for k, v in once.breakdown.items() if k not in ("checkpoint recompute", "loss"))
    loss = once.breakdown["loss"]
    extra = max(first, first - once.breakdown["depth_head"] + loss) - loss
    assert twice.breakdown["time-reversed pass"] == extra and twice.activations == once.activations + extra
    assert once.held_in_backward == 0 and twice.held_in_backward == first
    assert twice.working_set == max(twice.activations, twice.gradients + first) > once.working_set
    assert "held in backward" in twice.format() and "held in backward" not in once.format()
