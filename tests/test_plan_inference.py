"""Inference memory plan: against profiler-counted CPU peaks, memory sizes, the longest window, the CLI."""

from __future__ import annotations

import pytest
import torch

from gpa_adapt.backbone import VGGTConfig, build_vggt
from gpa_adapt.backbone.layers import Block
from gpa_adapt.backbone.rope import RotaryPositionEmbedding2D
from gpa_adapt.cli import main
from gpa_adapt.errors import ConfigError
from gpa_adapt.plan_inference import (
    block_inference_bytes,
    max_inference_window,
    measured_peak_bytes,
    parse_memory,
    plan_inference_memory,
)
from repo_scripts import load_script


def _benchmark():
    """``benchmarks/inference_memory.py``: its medium network is the one measured here."""
    return load_script("benchmarks/inference_memory.py")


def medium_config() -> VGGTConfig:
    """Width 384, VGGT-1B's depth (24) and taps (4, 11, 17, 23), camera + depth heads."""
    return _benchmark().medium_config()


@pytest.fixture(scope="module")
def medium_model():
    torch.manual_seed(0)
    return build_vggt(medium_config()).eval()


def test_measured_peak_counts_tensors_alive():
    def work():
        a = torch.empty(1000, 1000)  # 4 MB
        b = torch.empty(2000, 1000)  # 8 MB, both alive: 12 MB
        del a
        c = torch.empty(500, 1000)  # 2 MB after a is gone: 10 MB
        return b, c

    (b, c), peak = measured_peak_bytes(work)
    assert peak == 12_000_000
    assert b.shape == (2000, 1000) and c.numel() == 500_000


def test_block_working_set_is_exact_on_cpu(single_thread):
    block = Block(384, 6, init_values=0.01, qk_norm=True, rope=RotaryPositionEmbedding2D(100.0))
    x = torch.randn(1, 2000, 384)
    positions = torch.randint(0, 10, (1, 2000, 2))
    with torch.no_grad():
        block(x, positions)
        _, peak = measured_peak_bytes(lambda: block(x, positions))
    assert peak + x.numel() * 4 == block_inference_bytes(2000, 384, 1536, mixed=False)


@pytest.mark.parametrize(
    ("frames", "hw", "keep_all", "chunk", "stage"),
    [
        (12, (70, 210), False, None, "DPT head chunk"),
        (12, (70, 210), True, 0, "DPT head chunk"),
        (48, (28, 84), False, None, "global attention block"),
    ],
)
def test_plan_matches_measured_cpu_peak_within_15_percent(
    medium_model, single_thread, frames, hw, keep_all, chunk, stage
):
    model = medium_model
    images = torch.rand(1, frames, 3, *hw)

    def run():
        if not keep_all:
            return model(images)
        tokens, start = model.forward_features(images)
        return model.camera_head(tokens), model.depth_head(tokens, images, start, frames_chunk_size=chunk)

    with torch.no_grad():
        run()  # warm-up
        _, measured = measured_peak_bytes(run)
    plan = plan_inference_memory(
        medium_config(), frames, hw, "fp32", keep_all_layers=keep_all, frames_chunk_size=chunk
    )
    assert plan.bottleneck == stage
    assert 0.85 * measured <= plan.working_set <= 1.15 * measured, (plan.working_set, measured)
    weights = sum(p.numel() for p in model.parameters()) * 4
    assert plan.weights == weights and plan.inputs == images.numel() * 4
    assert plan.peak == weights + images.numel() * 4 + plan.working_set


def test_lean_plan_keeps_fewer_layers_and_bf16_shrinks_only_the_transients():
    config = VGGTConfig.preset("vggt-1b").with_heads(("camera", "depth"))
    lean = plan_inference_memory(config, 100, (154, 518), "bf16")
    full = plan_inference_memory(config, 100, (154, 518), "bf16-mixed", keep_all_layers=True)
    fp32 = plan_inference_memory(config, 100, (154, 518), "fp32")
    assert lean.kept_layers == (4, 11, 17, 23) and len(full.kept_layers) == 24
    assert full.kept_outputs == 6 * lean.kept_outputs
    assert lean.peak < full.peak
    assert lean.weights == fp32.weights  # fp32 weights, no autocast cache without grad
    assert lean.kept_outputs == fp32.kept_outputs  # the residual stream stays fp32 under autocast
    assert lean.aggregator_stage < fp32.aggregator_stage  # bf16 linears and SDPA
    assert "peak (estimate)" in lean.format() and "4, 11, 17, 23" in lean.format()
    with pytest.raises(ConfigError, match="precision 'fp8' unknown"):
        plan_inference_memory(config, 10, (154, 518), "fp8")
    with pytest.raises(ConfigError, match="not a multiple of the patch size 14"):
        plan_inference_memory(config, 10, (150, 518), "bf16")
    with pytest.raises(ConfigError, match="window >= 1"):
        plan_inference_memory(config, 0, (154, 518), "bf16")


def test_max_window_is_the_longest_that_fits():
    config = VGGTConfig.preset("vggt-1b").with_heads(("camera", "depth"))
    budget = parse_memory("24GB")
    longest = max_inference_window(config, (154, 518), "bf16", budget)
    assert longest > 100
    assert plan_inference_memory(config, longest, (154, 518), "bf16").peak <= budget
    assert plan_inference_memory(config, longest + 1, (154, 518), "bf16").peak > budget
    assert max_inference_window(config, (154, 518), "bf16", parse_memory("1GB")) == 0


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("80GiB", 80 * 2**30),
        ("24GB", 24 * 10**9),
        ("512MiB", 512 * 2**20),
        ("1.5 gib", 3 * 2**29),
        ("1000", 1000),
    ],
)
def test_parse_memory(text, expected):
    assert parse_memory(text) == expected


@pytest.mark.parametrize("text", ["80 GiBs", "lots", "", "-3GB", "0GB", "GB"])
def test_parse_memory_errors_name_the_value(text):
    with pytest.raises(ConfigError, match="memory size"):
        parse_memory(text)


def test_cli_plan_inference_and_max_window(capsys):
    args = ["plan", "--inference", "--preset", "vggt-1b", "--size", "154x518", "--precision", "bf16"]
    assert main([*args, "--window", "100"]) == 0
    printed = capsys.readouterr().out
    config = VGGTConfig.preset("vggt-1b").with_heads(("camera", "depth"))
    assert printed.strip() == plan_inference_memory(config, 100, (154, 518), "bf16").format()
    assert main([*args, "--max-window", "--memory", "80GiB"]) == 0
    printed = capsys.readouterr().out
    longest = max_inference_window(config, (154, 518), "bf16", 80 * 2**30)
    assert f": {longest} frames" in printed.splitlines()[0]
    assert main([*args, "--max-window", "--memory", "eighty"]) == 2
    assert "memory size 'eighty'" in capsys.readouterr().err
    assert main([*args]) == 2
    assert "--window N, or --max-window with --memory" in capsys.readouterr().err
    assert main(["plan"]) == 2
    assert "--recipe" in capsys.readouterr().err
