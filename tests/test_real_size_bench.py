"""``benchmarks/real_size.py``: what its meter counts, which phases it runs and cleans, and (slow)
the whole rehearsal on a small network."""

from __future__ import annotations

import json

import pytest
import torch

from repo_scripts import load_script


def test_meter_counts_tensor_bytes_and_marks_the_phases():
    module = load_script("benchmarks/real_size.py")
    meter = module.Span()
    with meter.measure(baseline=100):
        first = torch.empty(4 << 20, dtype=torch.uint8)  # 4 MiB, alive to the end
        load_script("benchmarks/real_size_meter.py").mark("forward")
        second = torch.empty(8 << 20, dtype=torch.uint8)  # 8 MiB more, freed at once
        del second
    record = meter.record
    assert record["tensor_increment"] == 12 << 20
    assert record["tensor_peak"] == 100 + (12 << 20)
    assert record["tensor_peak_forward"] == 100 + (4 << 20)  # the high-water mark before the marker
    assert record["rss_peak"] >= record["rss_start"] > 0 and record["seconds"] > 0
    del first


def test_phases_rerun_what_a_later_phase_needs_and_clean_what_none_needs(tmp_path):
    module = load_script("benchmarks/real_size.py")
    assert module._pending(tmp_path, ["export"]) == ["checkpoint", "fit", "export"]
    (tmp_path / "vggt.safetensors").write_bytes(b"x")
    (tmp_path / "straight").mkdir()
    assert module._pending(tmp_path, ["export", "predict"]) == ["export", "predict"]
    (tmp_path / "resumed").mkdir()
    module._clean(tmp_path, ["export", "predict"])  # export reads the checkpoint and the fit run
    assert sorted(p.name for p in tmp_path.iterdir()) == ["straight", "vggt.safetensors"]
    module._clean(tmp_path, ["predict"])
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_small_rehearsal_runs_every_phase(tmp_path, capsys):
    module = load_script("benchmarks/real_size.py")
    threads = torch.get_num_threads()
    try:
        assert module.main(["--preset", "small", "--out", str(tmp_path), "--budget", "1GiB"]) == 0
    finally:
        torch.set_num_threads(threads)
    results = json.loads((tmp_path / "results.json").read_text())
    phases = results["phases"]
    assert set(phases) == {"checkpoint", "fit", "stop", "resume", "export", "predict", "budget", "bf16"}
    fit = phases["fit"]
    assert [s["step"] for s in fit["steps"]] == [1, 2]
    assert all(torch.isfinite(torch.tensor(s["loss"])) for s in fit["steps"])
    changes = fit["changes"]
    assert changes["trainable_changed"] == changes["trainable"] > 0 and changes["frozen_changed"] == []
    assert phases["stop"]["interrupted_at"] == 1
    assert phases["resume"]["equal_to_straight"]["equal"]
    assert phases["export"]["exit"] == 0 and phases["export"]["equal_to_fit_export"]["equal"]
    layout = phases["export"]["layout"]
    assert layout["keys_outside_official"] == [] and layout["shape_mismatches"] == []
    assert phases["predict"]["exit"] == 0 and len(phases["predict"]["kept_layers_per_window"]) == 4
    assert phases["budget"]["steps"][0]["tensor_peak"] > 0
    assert "plan/meas" in capsys.readouterr().out
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix == ".safetensors") == []  # cleaned
