"""Checkpoint loading: sources, prefixes, heads, config inference, safety and error messages."""

from __future__ import annotations

import json
import logging
import os
import pickle
import shutil
import struct
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from gpa_adapt.backbone.config import VGGTConfig
from gpa_adapt.backbone.loading import (
    CONFIG_METADATA_KEY,
    infer_config,
    infer_config_with_assumptions,
    load_backbone,
    read_checkpoint_shapes,
    resolve_checkpoint,
    save_backbone,
)
from gpa_adapt.backbone.vggt import build_vggt
from gpa_adapt.errors import CheckpointError, ConfigError

DATA = Path(__file__).parent / "data"
TINY_FILE = DATA / "tiny-reference.safetensors"
MANIFEST = DATA / "vggt-1b-state-dict.tsv"
TINY_CAMERA_HEADS = {"camera_head.num_heads": 4}  # not visible in shapes (see infer_config)


@pytest.fixture(scope="module")
def reference() -> dict[str, torch.Tensor]:
    return load_file(str(TINY_FILE))


@pytest.fixture(scope="module")
def tiny_state(reference) -> dict[str, torch.Tensor]:
    return {k[len("model.") :]: v for k, v in reference.items() if k.startswith("model.")}


def _assert_weights_equal(model: torch.nn.Module, state: dict[str, torch.Tensor]) -> None:
    loaded = model.state_dict()
    assert set(loaded) == set(state)
    for name, tensor in state.items():
        assert torch.equal(loaded[name], tensor), name


def _write_st(path: Path, state: dict[str, torch.Tensor]) -> Path:
    save_file({k: v.contiguous() for k, v in state.items()}, str(path))
    return path


# ------------------------------------------------------------------------------------------ sources


def test_reference_file_loads_with_prefix_and_ignores_other_tensors(tiny_state):
    model, report = load_backbone(TINY_FILE, return_report=True)
    _assert_weights_equal(model, tiny_state)
    assert report.prefix == "model."
    assert len(report.ignored) == 84 and "input.images" in report.ignored
    assert report.config_source == "inferred"
    assert report.skipped == report.missing == report.unexpected == ()
    assert model.load_report is report
    assert all(p.device.type == "cpu" for p in model.parameters())
    assert model.aggregator.patch_embed.mask_token.requires_grad is False


def test_loaded_tiny_model_reproduces_reference_outputs(reference):
    model = load_backbone(TINY_FILE, overrides=TINY_CAMERA_HEADS, heads=("camera", "depth")).eval()
    with torch.no_grad():
        out = model(reference["input.images"])
    for key in ("pose_enc", "depth", "depth_conf"):
        torch.testing.assert_close(out[key], reference[f"output.{key}"], atol=1e-5, rtol=1e-4)


def test_save_backbone_round_trip_uses_metadata_config(tmp_path, tiny_state):
    config = VGGTConfig.preset("tiny")
    model = load_backbone(TINY_FILE, config)
    path = tmp_path / "tiny.safetensors"
    size = save_backbone(model, path)
    assert size == path.stat().st_size
    assert load_file(str(path)).keys() == tiny_state.keys()
    again, report = load_backbone(path, return_report=True)
    assert report.config_source == "metadata" and report.assumed == {}
    assert again.config == config
    _assert_weights_equal(again, tiny_state)


def test_pt_state_dict_round_trip(tmp_path, tiny_state):
    torch.save(tiny_state, tmp_path / "tiny.pt")
    model, report = load_backbone(tmp_path / "tiny.pt", return_report=True)
    _assert_weights_equal(model, tiny_state)
    assert report.prefix == ""


def test_pt_checkpoint_with_nested_state_dict(tmp_path, tiny_state):
    nested = {"epoch": 3, "state_dict": {f"model.{k}": v for k, v in tiny_state.items()}}
    torch.save(nested, tmp_path / "run.pth")
    _assert_weights_equal(load_backbone(tmp_path / "run.pth"), tiny_state)


@pytest.mark.parametrize("prefix", ["module.", "model.", "module.model."])
def test_prefixed_keys_load(tmp_path, tiny_state, prefix):
    path = _write_st(tmp_path / "p.safetensors", {prefix + k: v for k, v in tiny_state.items()})
    model, report = load_backbone(path, return_report=True)
    assert report.prefix == prefix and report.ignored == ()
    _assert_weights_equal(model, tiny_state)


def test_directory_prefers_safetensors(tmp_path, tiny_state):
    _write_st(tmp_path / "model.safetensors", tiny_state)
    torch.save({k: torch.zeros_like(v) for k, v in tiny_state.items()}, tmp_path / "model.pt")
    assert resolve_checkpoint(tmp_path) == tmp_path / "model.safetensors"
    _assert_weights_equal(load_backbone(tmp_path), tiny_state)


def test_directory_with_model_pt(tmp_path, tiny_state):
    torch.save(tiny_state, tmp_path / "model.pt")
    _assert_weights_equal(load_backbone(tmp_path), tiny_state)


def _hub_cache(root: Path, tiny_state) -> tuple[Path, str]:
    """``root/models--facebook--VGGT-1B`` laid out like the Hugging Face cache (blob + symlink)."""
    repo = root / "models--facebook--VGGT-1B"
    rev = "0123456789abcdef0123456789abcdef01234567"
    (repo / "blobs").mkdir(parents=True)
    (repo / "refs").mkdir()
    (repo / "snapshots" / rev).mkdir(parents=True)
    _write_st(repo / "blobs" / "deadbeef", tiny_state)
    os.symlink("../../blobs/deadbeef", repo / "snapshots" / rev / "model.safetensors")
    (repo / "refs" / "main").write_text(rev + "\n")
    return repo, rev


def test_hub_cache_layout(tmp_path, tiny_state):
    repo, rev = _hub_cache(tmp_path / "hub", tiny_state)
    stale = repo / "snapshots" / "old"
    stale.mkdir()
    torch.save({k: torch.zeros_like(v) for k, v in tiny_state.items()}, stale / "model.pt")
    expected = repo / "snapshots" / rev / "model.safetensors"
    assert resolve_checkpoint(repo) == expected
    assert resolve_checkpoint(tmp_path / "hub", repo_id="facebook/VGGT-1B") == expected
    assert resolve_checkpoint(tmp_path / "hub") == expected
    assert resolve_checkpoint(repo, revision="old") == stale / "model.pt"
    _assert_weights_equal(load_backbone(repo), tiny_state)


def test_hub_cache_errors_name_the_problem(tmp_path, tiny_state):
    repo, rev = _hub_cache(tmp_path / "hub", tiny_state)
    with pytest.raises(CheckpointError, match="no folder models--org--other"):
        resolve_checkpoint(tmp_path / "hub", repo_id="org/other")
    (repo / "refs" / "main").write_text("feedface")
    with pytest.raises(
        CheckpointError, match=r"names revision feedface but .*snapshots/feedface does not exist"
    ):
        resolve_checkpoint(repo)
    (repo / "refs" / "main").write_text(rev)
    (repo / "blobs" / "deadbeef").unlink()
    with pytest.raises(CheckpointError, match="broken link"):
        load_backbone(repo)


def test_module_source_is_returned_as_is_or_as_a_view(tiny_state):
    module = load_backbone(TINY_FILE)
    assert load_backbone(module) is module
    view, report = load_backbone(module, heads=("camera", "depth"), return_report=True)
    assert view is not module and report.heads == ("camera", "depth")
    assert view.aggregator is module.aggregator and view.depth_head is module.depth_head
    assert view.point_head is None and view.track_head is None
    assert module.point_head is not None and module.track_head is not None
    assert module.config.heads == VGGTConfig.HEADS and view.config.heads == ("camera", "depth")
    images = torch.rand(1, 1, 3, 14, 14)
    with torch.no_grad():
        out = view.eval()(images)
    assert "depth" in out and "world_points" not in out
    _assert_weights_equal(module, tiny_state)


def test_module_source_validation():
    with pytest.raises(CheckpointError, match="no 'aggregator' submodule"):
        load_backbone(torch.nn.Linear(2, 2))
    with torch.device("meta"):
        meta_model = build_vggt(VGGTConfig.preset("tiny"))
    with pytest.raises(CheckpointError, match="meta device"):
        load_backbone(meta_model)


# ------------------------------------------------------------------------------------------ heads, dtype


def test_switched_off_heads_are_skipped_not_errors(caplog, tiny_state):
    with caplog.at_level(logging.INFO, logger="gpa_adapt.backbone.loading"):
        model, report = load_backbone(TINY_FILE, heads=("camera", "depth"), strict=True, return_report=True)
    expected_skips = sorted(k for k in tiny_state if k.startswith(("point_head.", "track_head.")))
    assert list(report.skipped) == expected_skips and len(expected_skips) > 100
    assert report.missing == report.unexpected == ()
    assert model.point_head is None and model.track_head is None and model.config.heads == ("camera", "depth")
    assert "skipping" in caplog.text and str(len(expected_skips)) in caplog.text
    _assert_weights_equal(model, {k: v for k, v in tiny_state.items() if k not in expected_skips})


def test_requested_head_absent_from_checkpoint(tmp_path, tiny_state):
    partial = {k: v for k, v in tiny_state.items() if not k.startswith(("point_head.", "track_head."))}
    path = _write_st(tmp_path / "gpa.safetensors", partial)
    model, report = load_backbone(path, return_report=True)
    assert report.absent_heads == ("point", "track") and report.heads == ("camera", "depth")
    _assert_weights_equal(model, partial)


def test_dtype_conversion(tiny_state):
    model = load_backbone(TINY_FILE, dtype="bfloat16")
    loaded = model.state_dict()
    for name, tensor in tiny_state.items():
        assert loaded[name].dtype == torch.bfloat16
        assert torch.equal(loaded[name], tensor.to(torch.bfloat16)), name
    assert model.aggregator._resnet_mean.dtype == torch.bfloat16


def test_non_strict_reports_missing_and_initialises_them(tmp_path, tiny_state):
    dropped = sorted(k for k in tiny_state if k.startswith("camera_head.trunk.1."))
    path = _write_st(tmp_path / "m.safetensors", {k: v for k, v in tiny_state.items() if k not in dropped})
    model, report = load_backbone(path, VGGTConfig.preset("tiny"), strict=False, return_report=True)
    assert list(report.missing) == dropped
    assert all(p.device.type == "cpu" for p in model.parameters())
    loaded = model.state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in tiny_state.items() if k not in dropped)


# ------------------------------------------------------------------------------------------ config inference


def _diff(a, b, path=""):
    if isinstance(a, dict):
        for key in a:
            yield from _diff(a[key], b[key], f"{path}.{key}" if path else key)
    elif a != b:
        yield path


def test_infer_tiny_config_is_honest_about_hidden_head_counts(tiny_state):
    shapes = {k: tuple(v.shape) for k, v in tiny_state.items()}
    inferred, assumed = infer_config_with_assumptions(shapes)
    tiny = VGGTConfig.preset("tiny")
    assert list(_diff(inferred.to_dict(), tiny.to_dict())) == ["camera_head.num_heads"]
    for hidden in (
        "camera_head.num_heads",
        "track_head.tracker.num_heads",
        "aggregator.patch_embed.num_heads",
    ):
        assert hidden in assumed
    assert assumed["track_head.tracker.num_heads"] == 8 == tiny.track_head.tracker.num_heads
    assert "aggregator.num_heads" not in assumed  # read from the QK-norm width
    assert infer_config(shapes, TINY_CAMERA_HEADS) == tiny


def test_inferred_head_count_matters(reference):
    model = load_backbone(TINY_FILE, heads=("camera",)).eval()
    with torch.no_grad():
        pose = model(reference["input.images"])["pose_enc"]
    assert not torch.allclose(pose, reference["output.pose_enc"], atol=1e-4)


def _manifest_meta_tensors() -> dict[str, torch.Tensor]:
    tensors = {}
    for line in MANIFEST.read_text().splitlines():
        name, shape, dtype = line.split("\t")
        assert dtype == "float32"
        tensors[name] = torch.empty([int(n) for n in shape.split("x")], device="meta")
    return tensors


def test_infer_vggt_1b_config_from_manifest():
    tensors = _manifest_meta_tensors()
    config = infer_config({k: t.shape for k, t in tensors.items()})
    assert config == VGGTConfig.preset("vggt-1b")
    with torch.device("meta"):
        network = build_vggt(config).state_dict()
    assert {k: tuple(t.shape) for k, t in network.items()} == {k: tuple(t.shape) for k, t in tensors.items()}


def test_infer_vggt_1b_without_heads():
    tensors = _manifest_meta_tensors()
    shapes = {k: t.shape for k, t in tensors.items() if k.startswith(("aggregator.", "depth_head."))}
    assert infer_config(shapes) == VGGTConfig.preset("vggt-1b").with_heads(["depth"])


# ------------------------------------------------------------------------------------------ safety


class _Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


@pytest.mark.parametrize("zipped", [True, False])
def test_malicious_pickle_is_refused(tmp_path, tiny_state, zipped):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    payload = {"aggregator.camera_token": tiny_state["aggregator.camera_token"], "x": _Payload(marker)}
    if zipped:
        torch.save(payload, path)
    else:
        path.write_bytes(pickle.dumps(payload, protocol=2))
    assert not marker.exists()
    with pytest.raises(CheckpointError, match=r"refused to load .*evil\.pt: it needs code to unpickle"):
        load_backbone(path)
    assert not marker.exists()


# ------------------------------------------------------------------------------------------ bad input


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match=r"nope\.safetensors does not exist"):
        load_backbone(tmp_path / "nope.safetensors")
    with pytest.raises(CheckpointError, match=r"must be a path or an nn\.Module, got int"):
        load_backbone(3)


def test_not_a_checkpoint(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    with pytest.raises(CheckpointError, match=r"notes\.txt is not a checkpoint"):
        load_backbone(text)
    fake = tmp_path / "fake.safetensors"
    fake.write_text("hello, world, not tensors")
    with pytest.raises(CheckpointError, match=r"fake\.safetensors is not a safetensors file"):
        load_backbone(fake)
    with pytest.raises(CheckpointError, match=r"holds neither model\.safetensors nor model\.pt"):
        load_backbone(tmp_path)


def test_truncated_safetensors(tmp_path):
    path = tmp_path / "cut.safetensors"
    data = TINY_FILE.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(
        CheckpointError, match=r"cut\.safetensors is truncated: tensor '.*' needs data up to byte"
    ):
        load_backbone(path)
    assert issubclass(CheckpointError, ValueError)


def test_corrupt_safetensors_header(tmp_path):
    data = bytearray(TINY_FILE.read_bytes())
    data[8] = ord("#")
    path = tmp_path / "bad.safetensors"
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"bad\.safetensors has a corrupt safetensors header"):
        load_backbone(path)


def test_inconsistent_safetensors_entry(tmp_path):
    header = {"aggregator.camera_token": {"dtype": "F32", "shape": [1, 2, 1, 48], "data_offsets": [0, 8]}}
    encoded = json.dumps(header).encode()
    path = tmp_path / "odd.safetensors"
    path.write_bytes(struct.pack("<Q", len(encoded)) + encoded + bytes(8))
    with pytest.raises(
        CheckpointError, match=r"odd\.safetensors, tensor 'aggregator.camera_token'.*needs 384 bytes"
    ):
        load_backbone(path)


def test_truncated_pt(tmp_path, tiny_state):
    torch.save(tiny_state, tmp_path / "full.pt")
    data = (tmp_path / "full.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 3])
    with pytest.raises(CheckpointError, match=r"cut\.pt is not a readable PyTorch file"):
        load_backbone(tmp_path / "cut.pt")


def test_not_a_vggt_checkpoint(tmp_path):
    path = _write_st(tmp_path / "other.safetensors", {"encoder.weight": torch.zeros(2)})
    with pytest.raises(
        CheckpointError, match=r"other\.safetensors is not a VGGT checkpoint.*encoder\.weight"
    ):
        load_backbone(path)


def test_missing_keys_are_listed_with_count(tmp_path, tiny_state):
    dropped = sorted(k for k in tiny_state if k.startswith("aggregator.frame_blocks.1."))
    assert len(dropped) == 18
    path = _write_st(tmp_path / "m.safetensors", {k: v for k, v in tiny_state.items() if k not in dropped})
    with pytest.raises(CheckpointError) as info:
        load_backbone(path, VGGTConfig.preset("tiny"))
    message = str(info.value)
    assert str(path) in message and "18 missing keys" in message and "(8 more)" in message
    assert all(key in message for key in dropped[:10]) and dropped[10] not in message
    assert not isinstance(info.value, KeyError)


def test_unexpected_keys_are_listed(tmp_path, tiny_state):
    extra = {"aggregator.extra.weight": torch.zeros(3), "camera_head.bonus": torch.zeros(1)}
    path = _write_st(tmp_path / "u.safetensors", {**tiny_state, **extra})
    with pytest.raises(
        CheckpointError, match=r"2 unexpected keys.*aggregator\.extra\.weight, camera_head\.bonus"
    ):
        load_backbone(path, VGGTConfig.preset("tiny"))
    _, report = load_backbone(path, VGGTConfig.preset("tiny"), strict=False, return_report=True)
    assert report.unexpected == ("aggregator.extra.weight", "camera_head.bonus")


def test_shape_mismatch_names_key_and_shapes(tmp_path, tiny_state):
    bad = dict(tiny_state)
    bad["depth_head.norm.weight"] = torch.zeros(95)
    bad["aggregator.camera_token"] = torch.zeros(1, 2, 1, 47)
    path = _write_st(tmp_path / "s.safetensors", bad)
    for strict in (True, False):
        with pytest.raises(CheckpointError) as info:
            load_backbone(path, VGGTConfig.preset("tiny"), strict=strict)
        message = str(info.value)
        assert str(path) in message and "2 shape mismatches" in message
        assert "aggregator.camera_token: expected (1, 2, 1, 48), found (1, 2, 1, 47)" in message
        assert "depth_head.norm.weight: expected (96,), found (95,)" in message


def test_bad_metadata_config(tmp_path, tiny_state):
    path = tmp_path / "meta.safetensors"
    save_file(dict(tiny_state), str(path), metadata={CONFIG_METADATA_KEY: json.dumps({"depth_hed": None})})
    with pytest.raises(CheckpointError, match=r"meta\.safetensors: metadata 'gpa_adapt.config'.*depth_hed"):
        load_backbone(path)


def test_read_checkpoint_shapes_reads_header_only(tmp_path):
    shutil.copy(TINY_FILE, tmp_path / "model.safetensors")
    shapes = read_checkpoint_shapes(tmp_path)
    assert shapes["model.aggregator.camera_token"] == (1, 2, 1, 48) and len(shapes) == 689


def test_bad_arguments_are_config_errors():
    with pytest.raises(ConfigError, match=r"unknown head\(s\) \['tracks'\]"):
        load_backbone(TINY_FILE, heads=("camera", "tracks"))
    with pytest.raises(ConfigError, match="'int8' is not a floating torch dtype"):
        load_backbone(TINY_FILE, dtype="int8")
    with pytest.raises(ConfigError, match=r"override 'camera_head\.num_head': no field"):
        load_backbone(TINY_FILE, overrides={"camera_head.num_head": 4})


def test_single_head_name_and_stored_half_precision(tmp_path, tiny_state):
    half = {k: v.to(torch.bfloat16) for k, v in tiny_state.items()}
    path = _write_st(tmp_path / "bf16.safetensors", half)
    model = load_backbone(path, heads="depth")
    assert model.config.heads == ("depth",)
    loaded = model.state_dict()
    assert all(loaded[k].dtype == torch.bfloat16 and torch.equal(loaded[k], half[k]) for k in loaded)


def test_write_refuses_tensor_that_differs_from_header(tmp_path):
    from gpa_adapt.backbone.checkpoint_files import write_safetensors

    path = tmp_path / "w.safetensors"
    specs = {"a": ((2, 3), torch.float32)}
    with pytest.raises(CheckpointError, match=r"tensor 'a' is \(3, 2\) torch.float32, but the header says"):
        write_safetensors(path, specs, lambda name: torch.zeros(3, 2))
    assert not path.exists() and list(tmp_path.iterdir()) == []
    write_safetensors(path, specs, lambda name: torch.arange(6.0).reshape(2, 3))
    assert torch.equal(load_file(str(path))["a"], torch.arange(6.0).reshape(2, 3))
