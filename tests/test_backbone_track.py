"""Track head: reference vectors of the tiny VGGT, VGGT-1B state-dict layout, and hand-checked pieces."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from gpa_adapt.backbone.config import TrackerConfig, TrackHeadConfig, VGGTConfig
from gpa_adapt.backbone.track_head import TrackHead
from gpa_adapt.backbone.tracker import (
    Tracker,
    flow_embedding,
    grid_position_embedding,
    sample_bilinear,
    sincos_axis_table,
)
from gpa_adapt.errors import ConfigError, DataError

DATA = Path(__file__).parent / "data"
CASES = ["", "b.", "c."]
TRACK_ATOL = 1e-3  # pixels
SCORE_ATOL, SCORE_RTOL = 1e-5, 1e-4
TRACK_PREFIX = "model.track_head."


@pytest.fixture(scope="module")
def reference() -> dict[str, torch.Tensor]:
    return load_file(DATA / "tiny-reference.safetensors")


@pytest.fixture(scope="module")
def tiny_config() -> VGGTConfig:
    with open(DATA / "tiny-reference.json") as f:
        return VGGTConfig.from_reference(json.load(f)["config"])


@pytest.fixture(scope="module")
def tiny_head(reference, tiny_config) -> TrackHead:
    cfg = tiny_config.track_head
    head = TrackHead(cfg, cfg.feature_extractor.dim_in).eval()
    state = {k[len(TRACK_PREFIX) :]: v for k, v in reference.items() if k.startswith(TRACK_PREFIX)}
    head.load_state_dict(state, strict=True)
    return head


def _run_head(head: TrackHead, reference: dict, prefix: str, num_layers: int, query=None):
    tokens = [reference[f"{prefix}intermediate.aggregator.{i}"] for i in range(num_layers)]
    query = reference[f"{prefix}input.query_points"] if query is None else query
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            return head(tokens, reference[f"{prefix}input.images"], 5, query)
    finally:
        torch.set_num_threads(threads)


def _assert_track_outputs(reference, prefix, track_list, track, vis, conf) -> None:
    assert len(track_list) == 4
    for i, coords in enumerate(track_list):
        expected = reference[f"{prefix}intermediate.track_list.{i}"]
        torch.testing.assert_close(coords, expected, atol=TRACK_ATOL, rtol=0, msg=f"{prefix}track_list.{i}")
    torch.testing.assert_close(track, reference[f"{prefix}output.track"], atol=TRACK_ATOL, rtol=0)
    torch.testing.assert_close(vis, reference[f"{prefix}output.vis"], atol=SCORE_ATOL, rtol=SCORE_RTOL)
    torch.testing.assert_close(conf, reference[f"{prefix}output.conf"], atol=SCORE_ATOL, rtol=SCORE_RTOL)


@pytest.mark.parametrize("prefix", CASES)
def test_track_head_reproduces_reference_from_stored_tokens(reference, tiny_config, tiny_head, prefix):
    track_list, vis, conf = _run_head(tiny_head, reference, prefix, tiny_config.aggregator.depth)
    _assert_track_outputs(reference, prefix, track_list, track_list[-1], vis, conf)


@pytest.mark.parametrize("prefix", CASES)
def test_vggt_track_outputs_match_reference(reference, tiny_config, prefix):
    from gpa_adapt.backbone.vggt import build_vggt

    model = build_vggt(tiny_config).eval()
    model.load_state_dict({k[len("model.") :]: v for k, v in reference.items() if k.startswith("model.")})
    head_outputs = []
    hook = model.track_head.register_forward_hook(lambda _m, _i, out: head_outputs.append(out))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            out = model(
                reference[f"{prefix}input.images"], query_points=reference[f"{prefix}input.query_points"]
            )
    finally:
        torch.set_num_threads(threads)
        hook.remove()
    assert len(head_outputs) == 1
    _assert_track_outputs(reference, prefix, head_outputs[0][0], out["track"], out["vis"], out["conf"])


def test_shared_query_points_broadcast_over_the_batch(reference, tiny_config, tiny_head):
    depth = tiny_config.aggregator.depth
    shared = reference["b.input.query_points"][1]  # (N, 2) of the second sequence
    tracks_b, vis_b, _ = _run_head(tiny_head, reference, "b.", depth)
    for query in (shared, shared[None]):
        tracks_u, vis_u, _ = _run_head(tiny_head, reference, "b.", depth, query=query)
        assert tracks_u[-1].shape == (2, 3, 2, 2)
        torch.testing.assert_close(tracks_u[-1][1], tracks_b[-1][1], atol=1e-5, rtol=0)
        torch.testing.assert_close(vis_u[1], vis_b[1])
        assert not torch.allclose(tracks_u[-1][0], tracks_b[-1][0])


def test_vggt_1b_track_head_matches_state_dict_manifest():
    rows = [
        line.split("\t")
        for line in (DATA / "vggt-1b-state-dict.tsv").read_text().splitlines()
        if line.startswith("track_head.")
    ]
    expected = [
        (name[len("track_head.") :], tuple(int(n) for n in shape.split("x"))) for name, shape, _ in rows
    ]
    with torch.device("meta"):
        head = TrackHead(VGGTConfig.preset("vggt-1b").track_head, dim_in=2048)
    got = [(name, tuple(t.shape)) for name, t in head.state_dict().items()]
    assert len(expected) == 394
    assert got == expected
    assert sum(p.numel() for p in head.tracker.parameters()) == 43_107_348
    assert sum(p.numel() for p in head.parameters()) == 65_941_396


def test_tracker_keeps_frame_zero_and_scales_to_pixels():
    torch.manual_seed(0)
    cfg = TrackerConfig(
        corr_levels=2, corr_radius=1, latent_dim=8, hidden_size=16, depth=1, num_heads=2, num_virtual_tracks=3
    )
    tracker = Tracker(cfg).eval()
    query = torch.tensor([[[3.0, 5.5], [10.25, 2.0], [0.0, 13.0]]])
    fmaps = torch.randn(1, 4, 8, 9, 7)
    with torch.no_grad():
        track_list, vis, conf = tracker(query, fmaps, iters=3)
    assert len(track_list) == 3
    for coords in track_list:
        assert coords.shape == (1, 4, 3, 2)
        torch.testing.assert_close(coords[:, 0], query, atol=0, rtol=0)
        assert not torch.allclose(coords[:, 1:], query[:, None].expand(-1, 3, -1, -1))
    assert vis.shape == conf.shape == (1, 4, 3)
    assert ((vis > 0) & (vis < 1)).all() and ((conf > 0) & (conf < 1)).all()


def test_tracker_without_confidence_and_gradients_flow():
    cfg = TrackerConfig(
        corr_levels=1,
        corr_radius=1,
        latent_dim=4,
        hidden_size=8,
        depth=1,
        num_heads=2,
        num_virtual_tracks=2,
        predict_conf=False,
    )
    tracker = Tracker(cfg)
    assert "conf_predictor.0.weight" not in tracker.state_dict()
    fmaps = torch.randn(2, 3, 4, 6, 6, requires_grad=True)
    track_list, vis, conf = tracker(torch.rand(2, 5, 2) * 10, fmaps, iters=2)
    assert conf is None
    (track_list[-1].sum() + vis.sum()).backward()
    assert fmaps.grad is not None and fmaps.grad.abs().sum() > 0


def test_sample_bilinear_is_exact_on_linear_ramps():
    height, width = 5, 7
    rows, cols = torch.meshgrid(torch.arange(float(height)), torch.arange(float(width)), indexing="ij")
    fmap = torch.stack([2.0 * cols + 0.5, -3.0 * rows + 1.0])[None]  # value = affine in (x, y)
    xy = torch.tensor([[[0.0, 0.0], [6.0, 4.0], [2.25, 1.75], [3.5, 0.5]]])
    out = sample_bilinear(fmap, xy, "border")
    expected = torch.stack([2.0 * xy[..., 0] + 0.5, -3.0 * xy[..., 1] + 1.0], dim=-1)
    torch.testing.assert_close(out, expected)
    outside = torch.tensor([[[-1.0, 2.0], [7.0, 2.0]]])
    torch.testing.assert_close(sample_bilinear(fmap, outside, "border")[0, :, 0], torch.tensor([0.5, 12.5]))
    # zero padding: half a pixel outside the last column blends with zeros
    half_out = torch.tensor([[[6.5, 2.0]]])
    torch.testing.assert_close(sample_bilinear(fmap, half_out, "zeros")[0, 0, 0], torch.tensor(0.5 * 12.5))


def test_grid_position_embedding_equals_sampling_the_full_table():
    channels, height, width = 20, 6, 9
    half = channels // 2
    cols = sincos_axis_table(width, half, torch.float32, torch.device("cpu"))
    rows = sincos_axis_table(height, half, torch.float32, torch.device("cpu"))
    table = torch.cat(
        [cols[None].expand(height, -1, -1), rows[:, None].expand(-1, width, -1)], dim=-1
    ).permute(2, 0, 1)[None]
    xy = torch.tensor([[[0.0, 0.0], [8.0, 5.0], [3.3, 2.7], [-2.0, 7.5], [4.5, 0.25]]])
    expected = sample_bilinear(table, xy, "border")
    torch.testing.assert_close(
        grid_position_embedding(xy, channels, height, width), expected, atol=1e-6, rtol=0
    )
    omega = 10000.0 ** (-torch.arange(half // 2, dtype=torch.float64) / (half / 2))
    torch.testing.assert_close(cols[3, : half // 2], torch.sin(3 * omega).float())
    torch.testing.assert_close(rows[2, half // 2 :], torch.cos(2 * omega).float())


def test_flow_embedding_hand_computed():
    flow = torch.tensor([[0.5, -2.0]])
    code = flow_embedding(flow, channels_per_axis=4, max_scale=518.0)
    assert code.shape == (1, 12)
    a = [0.0, 2 * 1000.0 / 4]  # a_m = 2m * 1000 / channels_per_axis
    expected = [
        math.sin(0.5 * a[0]),
        math.cos(0.5 * a[0]),
        math.sin(0.5 * a[1]),
        math.cos(0.5 * a[1]),
        math.sin(-2.0 * a[0]),
        math.cos(-2.0 * a[0]),
        math.sin(-2.0 * a[1]),
        math.cos(-2.0 * a[1]),
        0.5 / 518,
        -2.0 / 518,
        0.5 / 518,
        -2.0 / 518,
    ]
    torch.testing.assert_close(code[0], torch.tensor(expected), atol=1e-5, rtol=0)


def test_bad_inputs_and_configs_are_rejected(tiny_head, reference):
    tokens = [reference[f"intermediate.aggregator.{i}"] for i in range(6)]
    images = reference["input.images"]
    with pytest.raises(DataError, match="query_points"):
        tiny_head(tokens, images, 5, torch.zeros(1, 3, 3))
    with pytest.raises(DataError, match="query_points"):
        tiny_head(tokens, images, 5, torch.zeros(2, 3, 2))  # batch 2 for a batch-1 sequence
    with pytest.raises(DataError, match="images"):
        tiny_head(tokens, images[0], 5, torch.zeros(3, 2))
    cfg = TrackHeadConfig()
    with pytest.raises(ConfigError, match="dim_in"):
        TrackHead(cfg, dim_in=96)
    cfg.tracker.latent_dim = 64
    with pytest.raises(ConfigError, match="latent_dim"):
        TrackHead(cfg, dim_in=2048)
    with pytest.raises(ConfigError, match="num_heads"):
        Tracker(TrackerConfig(hidden_size=30, num_heads=8))


def test_correlation_window_uses_reference_transposed_layout():
    tracker = Tracker(TrackerConfig(corr_levels=1, corr_radius=1, latent_dim=4, hidden_size=8, num_heads=2))
    offsets = tracker.window_offsets
    # sample k = 3 i + j sits at (x + d_i, y + d_j): the y offset varies fastest
    assert offsets[:4].tolist() == [[-1.0, -1.0], [-1.0, 0.0], [-1.0, 1.0], [0.0, -1.0]]
    ramp_x = torch.arange(6.0).expand(5, 6)  # feature channel 0 is the column index x
    fmap = torch.cat([ramp_x[None], torch.zeros(3, 5, 6)])[None]
    track_feat = torch.tensor([1.0, 0.0, 0.0, 0.0]).reshape(1, 1, 1, 4)
    coords = torch.tensor([2.0, 3.0]).reshape(1, 1, 1, 2)
    corr = tracker._correlate([fmap], track_feat, coords)[0, 0, 0]
    expected = torch.tensor([1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 3.0, 3.0, 3.0]) / math.sqrt(4.0)
    torch.testing.assert_close(corr, expected)
