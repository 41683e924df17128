"""Exporting a training checkpoint holds about one copy of the weights: the file (weights and AdamW
moments) is memory-mapped, the network built without weights, the output written tensor by tensor."""

from __future__ import annotations

import json
import subprocess
import sys

import lightning
import torch
from safetensors.torch import load_file

from gpa_adapt.adapt import GPAModule
from gpa_adapt.backbone import VGGTConfig, build_vggt, load_backbone
from gpa_adapt.backbone.config import AggregatorConfig, CameraHeadConfig, DinoConfig, DPTHeadConfig

# peak resident memory of `load_module(ckpt).export(out)` in a fresh process, over its start
EXPORT = r"""
import json, sys
from gpa_adapt.adapt import load_module
def status(field):
    with open("/proc/self/status") as f:
        return 1024 * int(next(l for l in f if l.startswith(field + ":")).split()[1])
import gpa_adapt.adapt.module, gpa_adapt.backbone.loading  # imports before the baseline
before = status("VmRSS")
load_module(sys.argv[1]).export(sys.argv[2])
print(json.dumps({"increment": status("VmHWM") - before}))
"""


def _config() -> VGGTConfig:
    """Width 256, 8 alternation steps: about 30 M parameters (120 MB of fp32 weights)."""
    dpt = DPTHeadConfig(
        dim_in=512, features=32, out_channels=(32, 64, 128, 128), intermediate_layer_idx=(1, 3, 5, 7)
    )
    return VGGTConfig(
        img_size=56,
        embed_dim=256,
        aggregator=AggregatorConfig(
            img_size=56,
            embed_dim=256,
            depth=8,
            num_heads=4,
            patch_embed=DinoConfig(img_size=56, embed_dim=256, depth=2, num_heads=4),
        ),
        camera_head=CameraHeadConfig(dim_in=512, trunk_depth=1, num_heads=4),
        depth_head=dpt,
        point_head=None,
        track_head=None,
    )


def test_export_of_a_training_checkpoint_holds_one_copy_of_the_weights(tmp_path):
    torch.manual_seed(0)
    module = GPAModule("tiny", model=build_vggt(_config()))
    weights = sum(p.numel() * p.element_size() for p in module.parameters())
    trainable = [p for p in module.parameters() if p.requires_grad]
    moments = {
        i: {"exp_avg": torch.randn_like(p), "exp_avg_sq": torch.rand_like(p)} for i, p in enumerate(trainable)
    }
    ckpt = tmp_path / "last.ckpt"
    torch.save(
        {
            "state_dict": module.state_dict(),
            "hyper_parameters": dict(module.hparams),
            "optimizer_states": [{"state": moments, "param_groups": []}],
            "global_step": 1,
            "pytorch-lightning_version": lightning.__version__,
        },
        ckpt,
    )
    out = tmp_path / "adapted.safetensors"
    result = subprocess.run(
        [sys.executable, "-c", EXPORT, str(ckpt), str(out)], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr[-2000:]
    increment = json.loads(result.stdout.strip().splitlines()[-1])["increment"]
    # reading the whole file (weights and moments) into a randomly initialised network took 4.2x
    assert increment < 1.5 * weights, (increment, weights, ckpt.stat().st_size)
    stored = load_file(out)
    assert all(torch.equal(stored[k], v) for k, v in module.model.state_dict().items())
    reread = load_backbone(out, heads=("camera", "depth"))
    assert {k: v.shape for k, v in reread.state_dict().items()} == {k: v.shape for k, v in stored.items()}
