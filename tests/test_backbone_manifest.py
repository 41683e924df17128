"""The VGGT-1B network built from the preset has exactly the official state-dict layout."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from gpa_adapt.backbone import VGGTConfig, build_vggt

DATA = Path(__file__).parent / "data"


def _manifest() -> list[tuple[str, str]]:
    rows = []
    for line in (DATA / "vggt-1b-state-dict.tsv").read_text().splitlines():
        name, shape, _dtype = line.split("\t")
        rows.append((name, shape))
    return rows


def _build_meta():
    with torch.device("meta"):
        return build_vggt(VGGTConfig.preset("vggt-1b"))


def test_state_dict_names_order_and_shapes_match_manifest():
    model = _build_meta()
    state = model.state_dict()
    got = [(name, "x".join(str(d) for d in t.shape)) for name, t in state.items()]
    assert got == _manifest()
    assert all(t.dtype == torch.float32 for t in state.values())


def test_parameter_counts_per_top_level_module_match_summary():
    summary = json.loads((DATA / "vggt-1b-summary.json").read_text())
    model = _build_meta()
    counts: dict[str, int] = {}
    tensors: dict[str, int] = {}
    for name, tensor in model.state_dict().items():
        top = name.split(".")[0]
        counts[top] = counts.get(top, 0) + tensor.numel()
        tensors[top] = tensors.get(top, 0) + 1
    assert counts == summary["per_top_level"]
    assert tensors == summary["per_top_level_tensors"]
    assert sum(counts.values()) == summary["total_elements"]
    parts = {
        key: sum(t.numel() for n, t in model.aggregator.state_dict().items() if n.startswith(key))
        for key in summary["aggregator_parts"]
    }
    assert parts == summary["aggregator_parts"]


def test_buffers_are_non_persistent_and_mask_token_frozen():
    summary = json.loads((DATA / "vggt-1b-summary.json").read_text())
    model = _build_meta()
    buffers = {f"aggregator.{name}": tuple(b.shape) for name, b in model.aggregator.named_buffers()}
    assert buffers == {b["name"]: tuple(b["shape"]) for b in summary["buffers_all"]}
    all_buffers = {name for name, _ in model.named_buffers()}
    assert not all_buffers & set(model.state_dict())
    frozen = [name for name, p in model.named_parameters() if not p.requires_grad]
    assert frozen == summary["params_requires_grad_false"]


def test_disabled_heads_are_absent_from_state_dict():
    with torch.device("meta"):
        model = build_vggt(VGGTConfig.preset("vggt-1b").with_heads(("camera", "depth")))
    tops = {name.split(".")[0] for name in model.state_dict()}
    assert tops == {"aggregator", "camera_head", "depth_head"}
    assert model.point_head is None and model.track_head is None
