"""``compile_backbone`` gives the eager outputs (fast check with the aot_eager backend, full in slow)."""

from __future__ import annotations

import pytest
import torch

from gpa_adapt.backbone import VGGTConfig, build_vggt
from gpa_adapt.backbone.layers import Block
from gpa_adapt.backbone.merging import enable_token_merging
from gpa_adapt.compile import compile_backbone, compiled_blocks


def test_one_block_traced_and_compiled_matches_eager():
    torch.manual_seed(0)
    block = Block(48, 3, qk_norm=True, init_values=0.01)
    x = torch.randn(2, 11, 48)
    expected = block(x)
    block.compile(backend="aot_eager")
    torch.testing.assert_close(block(x), expected, atol=1e-6, rtol=1e-6)


def test_compiled_blocks_lists_every_transformer_block():
    model = build_vggt(VGGTConfig.preset("tiny").with_heads(["camera"]))
    agg = model.aggregator
    assert len(compiled_blocks(model)) == 2 * agg.cfg.depth + agg.cfg.patch_embed.depth
    assert len(compiled_blocks(model, include_embedder=False)) == 2 * agg.cfg.depth


@pytest.mark.slow
@pytest.mark.parametrize("merging", [False, True])
def test_compiled_tiny_model_matches_eager(merging):
    torch.manual_seed(0)
    model = build_vggt(VGGTConfig.preset("tiny").with_heads(["camera", "depth"])).eval()
    images = torch.rand(1, 3, 3, 28, 42)
    if merging:
        enable_token_merging(model, ratio=0.3)
    with torch.no_grad():
        expected = model(images)
        compile_backbone(model)
        got = model(images)
    for key in ("pose_enc", "depth", "depth_conf"):
        torch.testing.assert_close(got[key], expected[key], atol=1e-4, rtol=1e-4)
