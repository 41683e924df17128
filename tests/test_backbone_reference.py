"""The tiny VGGT network reproduces the reference implementation's stored tensors.

Track outputs (``track``, ``vis``, ``conf``, ``intermediate.track_list.*``) are checked by
``test_track_outputs_match_reference`` in ``tests/test_backbone_track.py``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from torch.utils.flop_counter import FlopCounterMode

from gpa_adapt.backbone import VGGTConfig, build_vggt, pose_encoding_to_extri_intri
from gpa_adapt.backbone import aggregator as aggregator_module
from gpa_adapt.errors import ConfigError, DataError
from repo_scripts import load_script

DATA = Path(__file__).parent / "data"
PREFIXES = ["", "b.", "c."]
TRACK_KEYS = ("output.track", "output.vis", "output.conf", "intermediate.track_list.")
ATOL, RTOL = 1e-5, 1e-4


@pytest.fixture(scope="module")
def reference() -> dict[str, torch.Tensor]:
    return load_file(str(DATA / "tiny-reference.safetensors"))


@pytest.fixture(scope="module")
def tiny_config() -> VGGTConfig:
    meta = json.loads((DATA / "tiny-reference.json").read_text())
    return VGGTConfig.from_reference(meta["config"])


def _weights(reference: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k.removeprefix("model."): v for k, v in reference.items() if k.startswith("model.")}


def _model(config: VGGTConfig, reference: dict[str, torch.Tensor]):
    model = build_vggt(config)
    weights = _weights(reference)
    own = model.state_dict()
    fitting = {k: v for k, v in weights.items() if k in own and own[k].shape == v.shape}
    model.load_state_dict(fitting, strict=fitting.keys() == weights.keys() == own.keys())
    return model.eval()


@pytest.fixture(scope="module")
def tiny_model(tiny_config, reference):
    model = build_vggt(tiny_config)
    model.load_state_dict(_weights(reference), strict=True)
    return model.eval()


def _flatten_outputs(out: dict) -> dict[str, torch.Tensor]:
    flat = {}
    for key, value in out.items():
        if isinstance(value, list):
            flat.update({f"output.{key}.{i}": t for i, t in enumerate(value)})
        else:
            flat[f"output.{key}"] = value
    return flat


@pytest.mark.parametrize("prefix", PREFIXES)
def test_outputs_match_reference(prefix, tiny_model, reference, single_thread):
    images = reference[prefix + "input.images"]
    with torch.no_grad():
        out = tiny_model(images, reference[prefix + "input.query_points"])
        tokens, patch_start_idx = tiny_model.forward_features(images)
        normed = (images - tiny_model.aggregator._resnet_mean) / tiny_model.aggregator._resnet_std
        patch_tokens = tiny_model.aggregator.patch_embed(normed.flatten(0, 1))
    ours = _flatten_outputs(out)
    ours.update({f"intermediate.aggregator.{i}": t for i, t in enumerate(tokens)})
    ours["intermediate.patch_embed_tokens"] = patch_tokens
    extrinsic, intrinsic = pose_encoding_to_extri_intri(out["pose_enc"], tuple(images.shape[-2:]))
    ours["derived.extrinsic_w2c"], ours["derived.intrinsic"] = extrinsic, intrinsic

    stored = {
        k.removeprefix(prefix): v
        for k, v in reference.items()
        if k.startswith(prefix) and not k.startswith(("model.", "b.", "c.") if prefix == "" else "model.")
    }
    expected = {
        k: v for k, v in stored.items() if not k.startswith("input.") and not k.startswith(TRACK_KEYS)
    }
    assert patch_start_idx == 5
    assert len(tokens) == 6
    assert len(expected) == 19
    for key, value in expected.items():
        assert key in ours, key
        assert ours[key].shape == value.shape and ours[key].dtype == value.dtype, key
        torch.testing.assert_close(ours[key], value, atol=ATOL, rtol=RTOL, msg=lambda m, k=key: f"{k}: {m}")
    track_keys = {k for k in ours if k.startswith(TRACK_KEYS)}
    assert track_keys == {"output.track", "output.vis", "output.conf"}


def test_four_dim_input_gets_batch_axis_and_train_mode_drops_images(tiny_model, reference):
    images = reference["input.images"]
    with torch.no_grad():
        out4 = tiny_model(images[0])
        tiny_model.train()
        try:
            out_train = tiny_model(images)
        finally:
            tiny_model.eval()
    torch.testing.assert_close(out4["pose_enc"], reference["output.pose_enc"], atol=ATOL, rtol=RTOL)
    assert out4["images"].shape == images.shape
    assert "images" not in out_train and "track" not in out_train
    with pytest.raises(DataError, match="images must be"):
        tiny_model(images[0, 0])
    with pytest.raises(DataError, match="not a multiple of the patch size 14"):
        tiny_model(images[..., :40])


@pytest.mark.parametrize("heads", [("camera",), ("depth",), ("point",), ("camera", "depth"), ()])
def test_each_head_can_be_switched_off(heads, tiny_config, reference, single_thread):
    model = _model(tiny_config.with_heads(heads), reference)
    with torch.no_grad():
        out = model(reference["input.images"], reference["input.query_points"])
    keys = {"images"}
    keys |= {"pose_enc", "pose_enc_list"} if "camera" in heads else set()
    keys |= {"depth", "depth_conf"} if "depth" in heads else set()
    keys |= {"world_points", "world_points_conf"} if "point" in heads else set()
    assert set(out) == keys
    for key in keys - {"images", "pose_enc_list"}:
        torch.testing.assert_close(out[key], reference[f"output.{key}"], atol=ATOL, rtol=RTOL)


def test_heads_callable_on_aggregator_tokens(tiny_model, reference):
    images = reference["b.input.images"]
    with torch.no_grad():
        tokens, start = tiny_model.forward_features(images)
        poses = tiny_model.camera_head(tokens)
        depth, conf = tiny_model.depth_head(tokens, images, start)
        depth_one_chunk, _ = tiny_model.depth_head(tokens, images, start, frames_chunk_size=1)
    assert len(poses) == 4
    torch.testing.assert_close(poses[-1], reference["b.output.pose_enc"], atol=ATOL, rtol=RTOL)
    torch.testing.assert_close(depth, reference["b.output.depth"], atol=ATOL, rtol=RTOL)
    torch.testing.assert_close(conf, reference["b.output.depth_conf"], atol=ATOL, rtol=RTOL)
    torch.testing.assert_close(depth_one_chunk, depth, atol=1e-6, rtol=1e-6)


def test_bf16_autocast_runs_and_stays_close(tiny_model, reference):
    images = reference["b.input.images"]
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = tiny_model(images)
        tokens, start = tiny_model.forward_features(images)
    for key in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
        assert out[key].dtype == torch.float32, key
        torch.testing.assert_close(out[key], reference[f"b.output.{key}"], atol=1e-2, rtol=1e-2)
    assert tokens[-1].dtype == torch.float32
    torch.testing.assert_close(tokens[-1], reference["b.intermediate.aggregator.5"], atol=0.08, rtol=0.05)
    assert not torch.equal(tokens[-1], reference["b.intermediate.aggregator.5"])
    with torch.no_grad():
        fp32_depth, _ = tiny_model.depth_head(tokens, images, start)
        fp32_pose = tiny_model.camera_head(tokens)[-1]
    torch.testing.assert_close(out["depth"], fp32_depth, atol=0, rtol=0)
    torch.testing.assert_close(out["pose_enc"], fp32_pose, atol=0, rtol=0)


def _manual_alternation(model, images, order, block_size):
    """Runs the aggregator blocks by hand in the spec's general alternation order."""
    agg = model.aggregator
    batch, frames = images.shape[:2]
    tokens, positions = agg.embed(images)
    n, c = tokens.shape[1:]
    outputs, fi, gi = [], 0, 0
    for _ in range(len(agg.frame_blocks) // block_size):
        kept = {"frame": [], "global": []}
        for kind in order:
            for _ in range(block_size):
                if kind == "frame":
                    tokens = agg.frame_blocks[fi](tokens.reshape(batch * frames, n, c), positions)
                    fi += 1
                else:
                    tokens = agg.global_blocks[gi](
                        tokens.reshape(batch, frames * n, c), positions.repeat(1, frames, 1)
                    )
                    gi += 1
                kept[kind].append(tokens.reshape(batch, frames, n, c))
        outputs += [torch.cat(pair, dim=-1) for pair in zip(kept["frame"], kept["global"], strict=True)]
    return outputs


@pytest.mark.parametrize(("order", "block_size"), [(("global", "frame"), 2), (("frame", "global"), 3)])
def test_aa_order_and_block_size_take_effect(order, block_size, tiny_config, reference):
    agg_cfg = dataclasses.replace(tiny_config.aggregator, aa_order=order, aa_block_size=block_size)
    config = dataclasses.replace(tiny_config, aggregator=agg_cfg).with_heads(("camera",))
    model = _model(config, reference)
    images = reference["input.images"]
    with torch.no_grad():
        tokens, _ = model.forward_features(images)
        manual = _manual_alternation(model, images, order, block_size)
    assert len(tokens) == 6
    for ours, expected in zip(tokens, manual, strict=True):
        torch.testing.assert_close(ours, expected, atol=0, rtol=0)
    assert not torch.allclose(tokens[-1], reference["intermediate.aggregator.5"], atol=1e-3)


def test_bad_alternation_config_is_rejected(tiny_config):
    with pytest.raises(ConfigError, match="aa_block_size"):
        build_vggt(
            dataclasses.replace(
                tiny_config, aggregator=dataclasses.replace(tiny_config.aggregator, aa_block_size=4)
            )
        )
    with pytest.raises(ConfigError, match="aa_order"):
        build_vggt(
            dataclasses.replace(
                tiny_config, aggregator=dataclasses.replace(tiny_config.aggregator, aa_order=("frame",))
            )
        )


def test_aggregator_options_change_structure_and_values(tiny_config, reference):
    base = tiny_config.with_heads(())
    agg = base.aggregator
    variants = {
        "qk_norm": dataclasses.replace(agg, qk_norm=False),
        "init_values": dataclasses.replace(agg, init_values=None),
        "registers": dataclasses.replace(agg, num_register_tokens=2),
        "rope": dataclasses.replace(agg, rope_freq=10.0),
    }
    images = reference["input.images"]
    ref_last = reference["intermediate.aggregator.5"]
    for name, cfg in variants.items():
        model = _model(dataclasses.replace(base, aggregator=cfg), reference)
        names = set(model.state_dict())
        with torch.no_grad():
            tokens, start = model.forward_features(images)
        if name == "qk_norm":
            assert not any("q_norm" in n for n in names)
        if name == "init_values":
            assert not any(n.endswith("ls1.gamma") and "patch_embed" not in n for n in names)
        if name == "registers":
            assert start == 3 and tokens[-1].shape[2] == ref_last.shape[2] - 2
            continue
        assert not torch.allclose(tokens[-1], ref_last, atol=1e-3), name


def test_gradient_checkpointing_is_explicit_and_gives_same_gradients(tiny_config, reference, monkeypatch):
    model = _model(tiny_config.with_heads(("camera", "depth")), reference).train()
    images = reference["input.images"]
    assert model.aggregator.gradient_checkpointing is False

    def grads():
        model.zero_grad()
        out = model(images)
        (out["pose_enc"].square().sum() + out["depth"].mean()).backward()
        return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

    plain = grads()
    calls = []
    original = aggregator_module.checkpoint
    monkeypatch.setattr(aggregator_module, "checkpoint", lambda *a, **k: calls.append(k) or original(*a, **k))
    model.aggregator.gradient_checkpointing = True
    assert model.aggregator.patch_embed.gradient_checkpointing is True
    checkpointed = grads()
    assert len(calls) == 12 and all(k == {"use_reentrant": False} for k in calls)
    assert plain.keys() == checkpointed.keys()
    for name in plain:
        torch.testing.assert_close(checkpointed[name], plain[name], atol=1e-6, rtol=1e-5)


def test_attention_hook_is_used_by_global_blocks(tiny_model, reference):
    seen = []
    attentions = [block.attn for block in tiny_model.aggregator.global_blocks]
    defaults = [attn.attention_fn for attn in attentions]
    for attn, default in zip(attentions, defaults, strict=True):
        attn.attention_fn = lambda q, k, v, f=default: seen.append(tuple(q.shape)) or f(q, k, v)
    try:
        with torch.no_grad():
            tokens, _ = tiny_model.forward_features(reference["b.input.images"])
    finally:
        for attn, default in zip(attentions, defaults, strict=True):
            attn.attention_fn = default
    torch.testing.assert_close(tokens[-1], reference["b.intermediate.aggregator.5"], atol=ATOL, rtol=RTOL)
    batch, frames, tokens_per_frame = tokens[-1].shape[:3]
    assert seen == [(batch, 3, frames * tokens_per_frame, 16)] * 6


def test_feature_only_dpt_head_shape(tiny_config, reference):
    model = _model(tiny_config, reference)
    images = reference["c.input.images"]
    with torch.no_grad():
        tokens, start = model.forward_features(images)
        features = model.track_head.feature_extractor(tokens, images, start)
    fe = tiny_config.track_head.feature_extractor
    assert features.shape == (1, 2, fe.features, 84 // fe.down_ratio, 42 // fe.down_ratio)


def test_benchmark_flop_formula_matches_torch_flop_counter(tiny_config):
    bench = load_script("benchmarks/backbone.py")
    config = tiny_config.with_heads(("camera", "depth", "point"))
    model = build_vggt(config).eval()
    images = torch.rand(2, 3, 3, 70, 56)
    with FlopCounterMode(display=False) as counter:
        model(images)
    # the CPU attention kernel is not counted by FlopCounterMode, so compare without attention
    assert counter.get_total_flops() == bench.vggt_forward_flops(config, 2, 3, 70, 56, attention=False)
    assert bench.vggt_forward_flops(config, 2, 3, 70, 56) > counter.get_total_flops()
