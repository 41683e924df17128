"""The aggregator stores only the layers the heads read; results are bit-identical to the full run."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from gpa_adapt.backbone import VGGTConfig, build_vggt
from gpa_adapt.errors import ConfigError


def _model(config: VGGTConfig | None = None):
    torch.manual_seed(0)
    return build_vggt(config or VGGTConfig.preset("tiny")).eval()


def _images(frames: int = 10, hw: tuple[int, int] = (28, 42)) -> torch.Tensor:
    return torch.rand(1, frames, 3, *hw, generator=torch.Generator().manual_seed(1))


def _full_path(model, images, query_points=None) -> dict[str, torch.Tensor]:
    """Today's path by hand: every layer kept, then each head on the full list."""
    tokens, start = model.forward_features(images)
    assert all(t is not None for t in tokens)
    out = {"pose_enc": model.camera_head(tokens)[-1]}
    out["depth"], out["depth_conf"] = model.depth_head(tokens, images, start)
    out["world_points"], out["world_points_conf"] = model.point_head(tokens, images, start)
    if query_points is not None:
        track_list, vis, conf = model.track_head(tokens, images, start, query_points)
        out["track"], out["vis"], out["conf"] = track_list[-1], vis, conf
    return out


def _stored_layers(model, images, query_points=None) -> tuple[dict, list[int]]:
    """Forward of ``model`` and the layer numbers its aggregator returned (a forward hook sees them)."""
    seen: list[list[int]] = []

    def record(_module, _args, output):
        seen.append([i for i, t in enumerate(output[0]) if t is not None])

    hook = model.aggregator.register_forward_hook(record)
    try:
        out = model(images, query_points)
    finally:
        hook.remove()
    assert len(seen) == 1
    return out, seen[0]


def test_head_layers_come_from_the_heads_configs():
    config = VGGTConfig.preset("tiny")
    assert _model(config).head_layers() == (1, 2, 4, 5)
    assert _model(config.with_heads(("camera",))).head_layers() == (5,)
    assert _model(config.with_heads(())).head_layers() == ()
    depth = dataclasses.replace(config.depth_head, intermediate_layer_idx=(0, 1, 2, -3))
    custom = dataclasses.replace(config, depth_head=depth).with_heads(("depth",))
    assert _model(custom).head_layers() == (0, 1, 2, 3)
    assert _model(
        dataclasses.replace(config, depth_head=depth).with_heads(("camera", "depth"))
    ).head_layers() == (
        0,
        1,
        2,
        3,
        5,
    )
    assert VGGTConfig.preset("vggt-1b").depth_head.intermediate_layer_idx == (4, 11, 17, 23)


def test_inference_keeps_only_head_layers_and_equals_the_full_path_exactly():
    model = _model()
    images = _images(10)  # 10 > frames_chunk_size 8: the DPT heads run in two chunks
    queries = torch.tensor([[[10.0, 12.0], [30.0, 20.0]]])
    with torch.no_grad():
        lean, stored = _stored_layers(model, images, queries)
        full = _full_path(model, images, queries)
    assert stored == [1, 2, 4, 5]
    assert model.depth_head.cfg.frames_chunk_size < images.shape[1]
    for key, value in full.items():
        assert torch.equal(lean[key], value), key


def test_forward_features_keeps_all_by_default_and_the_requested_layers_on_demand():
    model = _model()
    images = _images(3)
    with torch.no_grad():
        full, start = model.forward_features(images)
        lean, lean_start = model.forward_features(images, keep_layers=(0, -1))
    assert start == lean_start == 5
    assert len(full) == len(lean) == 6
    assert [i for i, t in enumerate(lean) if t is not None] == [0, 5]
    assert torch.equal(lean[0], full[0]) and torch.equal(lean[5], full[5])
    with pytest.raises(ConfigError, match="keep_layers entry 6 is out of range for depth 6"):
        model.forward_features(images, keep_layers=(6,))
    with pytest.raises(ConfigError, match="reads aggregator layer 1, which was not kept"):
        model.depth_head(lean, images, start)
    with pytest.raises(ConfigError, match="camera head reads aggregator layer -1, which was not kept"):
        model.camera_head(model.forward_features(images, keep_layers=(0,))[0])


def test_keep_layers_with_alternation_blocks_of_two():
    config = VGGTConfig.preset("tiny").with_heads(("camera", "depth"))
    agg = dataclasses.replace(config.aggregator, aa_block_size=2, aa_order=("global", "frame"))
    model = _model(dataclasses.replace(config, aggregator=agg))
    images = _images(3)
    with torch.no_grad():
        full, _ = model.forward_features(images)
        lean, _ = model.forward_features(images, keep_layers=(1, 2, 5))
    assert [i for i, t in enumerate(lean) if t is not None] == [1, 2, 5]
    for i in (1, 2, 5):
        assert torch.equal(lean[i], full[i])


def test_training_with_grad_still_works_and_gradients_equal_the_full_path():
    model = _model(VGGTConfig.preset("tiny").with_heads(("camera", "depth"))).train()
    images = _images(3)

    def grads(run) -> dict[str, torch.Tensor]:
        model.zero_grad(set_to_none=True)
        out = run()
        (out["pose_enc"].square().sum() + out["depth"].mean()).backward()
        return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

    lean = grads(lambda: _stored_layers(model, images)[0])
    tokens_full = {}

    def full():
        tokens, start = model.forward_features(images)
        tokens_full["n"] = sum(t is not None for t in tokens)
        depth, _ = model.depth_head(tokens, images, start)
        return {"pose_enc": model.camera_head(tokens)[-1], "depth": depth}

    reference = grads(full)
    assert tokens_full["n"] == 6
    assert lean.keys() == reference.keys()
    assert any(n.startswith("aggregator.global_blocks") for n in lean)
    for name in reference:
        assert torch.equal(lean[name], reference[name]), name
    _, stored = _stored_layers(model, images)
    assert stored == [1, 2, 4, 5]


def _rope_by_halves(x: torch.Tensor, positions: torch.Tensor, base: float = 100.0) -> torch.Tensor:
    """The textbook form: rotate-half on the row half and on the column half separately."""

    def rotate(part: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        dim = part.shape[-1]
        inv_freq = 1.0 / (base ** (torch.arange(0, dim, 2).float() / dim))
        angles = pos.to(torch.float32)[..., None] * inv_freq
        angles = torch.cat([angles, angles], dim=-1)[:, None]
        first, second = part.chunk(2, dim=-1)
        rotated = torch.cat([-second, first], dim=-1)
        return part * angles.cos().to(part.dtype) + rotated * angles.sin().to(part.dtype)

    half = x.shape[-1] // 2
    return torch.cat([rotate(x[..., :half], positions[..., 0]), rotate(x[..., half:], positions[..., 1])], -1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_rope_one_pass_with_cached_tables_is_bit_identical_to_rotating_halves(dtype):
    from gpa_adapt.backbone.rope import RotaryPositionEmbedding2D, patch_positions

    rope = RotaryPositionEmbedding2D(100.0)
    positions = patch_positions(3, 5, 5)[None]
    qkv = torch.randn(2, positions.shape[1], 3, 4, 16, dtype=dtype).permute(2, 0, 3, 1, 4)
    q, k = qkv[0], qkv[1]  # non-contiguous views, as in Attention
    first = rope(q, positions)
    assert len(rope._tables) == 1
    second = rope(k, positions)  # reuses the tables
    assert len(rope._tables) == 1
    assert torch.equal(first, _rope_by_halves(q, positions))
    assert torch.equal(second, _rope_by_halves(k, positions))
    other = positions.repeat(1, 2, 1)
    assert torch.equal(rope(q.repeat(1, 1, 2, 1), other), _rope_by_halves(q.repeat(1, 1, 2, 1), other))
    del positions, other
    import gc

    gc.collect()
    assert rope._tables == {}  # entries die with their positions tensors


@pytest.mark.parametrize(("channels", "height", "width"), [(128, 22, 74), (16, 7, 9)])
def test_separable_uv_embedding_is_bit_identical_to_the_full_grid(channels, height, width):
    import math

    from gpa_adapt.backbone.dpt import uv_position_embedding

    aspect = width / height
    span_x, span_y = aspect / math.sqrt(aspect**2 + 1), 1 / math.sqrt(aspect**2 + 1)
    u = torch.linspace(-span_x * (width - 1) / width, span_x * (width - 1) / width, width)
    v = torch.linspace(-span_y * (height - 1) / height, span_y * (height - 1) / height, height)
    grid_v, grid_u = torch.meshgrid(v, u, indexing="ij")
    omega = 1.0 / 100.0 ** (torch.arange(channels // 4, dtype=torch.float64) / (channels / 4))

    def sincos(pos):
        angles = pos.reshape(-1).double()[:, None] * omega[None]
        return torch.cat([angles.sin(), angles.cos()], dim=1).float()

    full = torch.cat([sincos(grid_u), sincos(grid_v)], dim=-1).reshape(height, width, channels)
    ours = uv_position_embedding(channels, height, width, aspect, torch.float32, torch.device("cpu"))
    assert ours.shape == (1, channels, height, width)
    assert torch.equal(ours, full.permute(2, 0, 1)[None])


def test_lean_forward_runs_under_inference_mode():
    model = _model()
    images = _images(3)
    with torch.no_grad():
        expected = model(images)
    with torch.inference_mode():
        out = model(images)
    assert torch.equal(out["depth"], expected["depth"]) and torch.equal(out["pose_enc"], expected["pose_enc"])


def test_model_pickles_after_a_forward_with_cached_rope_tables():
    import copy
    import io

    from gpa_adapt.backbone.rope import patch_positions

    model = _model()
    images = _images(2)
    positions = patch_positions(2, 3, 5)[None]  # kept alive: its tables stay in the cache
    with torch.no_grad():
        expected = model(images)["depth"]
        model.aggregator.rope(torch.randn(1, 3, positions.shape[1], 16), positions)
        assert len(model.aggregator.rope._tables) == 1
        buffer = io.BytesIO()
        torch.save(model, buffer)
        buffer.seek(0)
        loaded = torch.load(buffer, weights_only=False)
        clone = copy.deepcopy(model)
        assert torch.equal(loaded(images)["depth"], expected)
        assert torch.equal(clone(images)["depth"], expected)


def test_no_grad_autocast_keeps_no_weight_copies_and_gives_the_same_outputs():
    from gpa_adapt.plan_inference import measured_peak_bytes

    torch.set_num_threads(1)
    model = _model(VGGTConfig.preset("tiny").with_heads(("camera", "depth")))
    images = _images(2)

    def run(cache: bool | None):
        kwargs = {} if cache is None else {"cache_enabled": cache}
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, **kwargs):
            return model(images)

    run(None)
    ours, peak = measured_peak_bytes(lambda: run(None))
    _, peak_no_cache = measured_peak_bytes(lambda: run(False))
    with torch.no_grad():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            tokens, start = model.forward_features(images)  # the default cache
        depth, _ = model.depth_head(tokens, images, start)  # heads run in fp32
    assert torch.equal(ours["depth"], depth)
    assert peak == peak_no_cache  # the default autocast context added ~2 bytes per aggregator weight
