"""Token merging in global attention: exact at ratio 0, exact for duplicate tokens, close otherwise."""

from __future__ import annotations

import pytest
import torch

from gpa_adapt.backbone import VGGTConfig, build_vggt
from gpa_adapt.backbone.layers import sdpa_attention
from gpa_adapt.backbone.merging import (
    TokenMergingAttention,
    disable_token_merging,
    enable_token_merging,
    expected_attended_tokens,
    merge_partition,
)
from gpa_adapt.errors import ConfigError

# 3 frames of a 2x3 patch grid with 5 special tokens: P = 11, N = 33 (worked out by hand):
# frame 0 (0..10) and the specials (11..15, 22..26) are protected, stride 10 protects 20 and 30;
# dst = cell corners (0,0) and (0,2) of frames 1, 2 = locals 5, 7; src = the rest.
HAND_SRC = [17, 19, 21, 28, 31, 32]
HAND_DST = [16, 18, 27, 29]


@pytest.fixture(scope="module")
def tiny_model():
    torch.manual_seed(0)
    return build_vggt(VGGTConfig.preset("tiny").with_heads(["camera", "depth"])).eval()


def test_partition_matches_hand_count():
    src, dst = merge_partition(3, (2, 3), 5)
    assert src.tolist() == HAND_SRC
    assert dst.tolist() == HAND_DST
    unprotected_first = merge_partition(3, (2, 3), 5, protect_first_frame=False)[0]
    assert {6, 8, 9} <= set(unprotected_first.tolist())  # frame-0 non-corner patches become src


@pytest.mark.parametrize(("ratio", "attended"), [(0.1, 30), (0.5, 27), (0.0, 33)])
def test_attended_token_count(ratio, attended):
    assert expected_attended_tokens(3, (2, 3), 5, ratio) == attended
    fn = TokenMergingAttention(ratio, 5)
    fn.grid_hw = (2, 3)
    q, k, v = torch.randn(3, 2, 2, 33, 8).unbind(0)
    assert fn(q, k, v).shape == q.shape
    assert fn.last_attended == attended


def _duplicated_qkv() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    torch.manual_seed(1)
    q, k, v = torch.randn(3, 2, 2, 33, 8).unbind(0)
    copies = {17: 16, 19: 18, 21: 18, 28: 27, 31: 29, 32: 29}
    for src, dst in copies.items():
        for t in (q, k, v):
            t[:, :, src] = t[:, :, dst]
    return q, k, v


def test_duplicate_tokens_merge_exactly():
    q, k, v = _duplicated_qkv()
    fn = TokenMergingAttention(0.5, 5)
    fn.grid_hw = (2, 3)
    merged = fn(q, k, v)
    assert fn.last_attended == 27
    torch.testing.assert_close(merged, sdpa_attention(q, k, v), atol=1e-5, rtol=1e-5)
    fn_plain = TokenMergingAttention(0.5, 5, proportional=False)
    fn_plain.grid_hw = (2, 3)
    assert (fn_plain(q, k, v) - sdpa_attention(q, k, v)).abs().max() > 1e-3  # size term matters


def test_merged_group_shares_its_dst_output():
    torch.manual_seed(2)
    q, k, v = torch.randn(3, 1, 2, 33, 8).unbind(0)
    fn = TokenMergingAttention(0.5, 5)
    fn.grid_hw = (2, 3)
    out = fn(q, k, v)
    merged_rows = [s for s in HAND_SRC if any(torch.equal(out[0, :, s], out[0, :, d]) for d in HAND_DST)]
    assert merged_rows == HAND_SRC  # all 6 src copied an output of some dst


def test_ratio_zero_is_exact_and_disable_restores(tiny_model):
    images = torch.rand(1, 3, 3, 28, 42)
    with torch.no_grad():
        base = tiny_model(images)
        with enable_token_merging(tiny_model, ratio=0.0):
            zero = tiny_model(images)
        handle = enable_token_merging(tiny_model, ratio=0.5)
        tiny_model(images)
        assert handle.attended_fraction == pytest.approx(27 / 33)
        assert disable_token_merging(tiny_model)
        assert not disable_token_merging(tiny_model)
        again = tiny_model(images)
    for key in ("pose_enc", "depth", "depth_conf"):
        assert torch.equal(base[key], zero[key])
        assert torch.equal(base[key], again[key])
    assert all(b.attn.attention_fn is sdpa_attention for b in tiny_model.aggregator.global_blocks)


def test_merging_stays_close_and_changes_something(tiny_model):
    images = torch.rand(1, 4, 3, 42, 56)
    with torch.no_grad():
        base_tokens, _ = tiny_model.aggregator(images)
        with enable_token_merging(tiny_model, ratio=0.5) as handle:
            merged_tokens, _ = tiny_model.aggregator(images)
    assert handle.attended_fraction < 0.8
    base, merged = base_tokens[-1], merged_tokens[-1]
    relative = (merged - base).norm() / base.norm()
    assert 0 < relative < 0.05


def test_gradients_flow_through_merging():
    fn = TokenMergingAttention(0.5, 5)
    fn.grid_hw = (2, 3)
    q, k, v = (t.requires_grad_() for t in torch.randn(3, 1, 2, 33, 8).clone().unbind(0))
    fn(q, k, v).sum().backward()
    assert all(t.grad is not None and torch.isfinite(t.grad).all() for t in (q, k, v))


def test_bad_arguments():
    with pytest.raises(ConfigError, match="ratio"):
        TokenMergingAttention(1.0, 5)
    with pytest.raises(ConfigError, match="expects a VGGT"):
        enable_token_merging(torch.nn.Linear(2, 2))
    fn = TokenMergingAttention(0.5, 5)
    with pytest.raises(RuntimeError, match="patch grid"):
        fn(*torch.randn(3, 1, 1, 33, 8).unbind(0))
    fn.grid_hw = (2, 3)
    with pytest.raises(ValueError, match="multiple of P=11"):
        fn(*torch.randn(3, 1, 1, 32, 8).unbind(0))
