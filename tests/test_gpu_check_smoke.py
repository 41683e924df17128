"""``benchmarks/gpu_check.py --device cpu --smoke`` runs every case of the prepared GPU check."""

from __future__ import annotations

import json

import torch

from repo_scripts import load_script


def test_gpu_check_smoke_mode_runs_every_case_on_cpu(tmp_path):
    module = load_script("benchmarks/gpu_check.py")
    threads = torch.get_num_threads()
    try:
        rows = module.main(["--device", "cpu", "--smoke", "--out", str(tmp_path / "rows.json")])
    finally:
        torch.set_num_threads(threads)
    inference = [r for r in rows if r["kind"] == "inference"]
    assert {(r["image"], r["frames"], r["merging"]) for r in inference} == {
        (image, frames, merging)
        for image, frames in (("42x28", 2), ("42x28", 6), ("42x42", 2))
        for merging in (False, True)
    }
    assert all(r["fps"] > 0 and r["plan_peak_bytes"] > 0 for r in inference)
    train = {(r["trainable"], r["checkpointing"]): r for r in rows if r["kind"] == "train"}
    assert set(train) == {
        ("heads", False),
        ("heads+global", False),
        ("full", False),
        ("full", True),
        ("kitti recipe", True),
    }
    assert all(
        r["loss"] == "GPALoss" and r["step_s"] > 0 and r["plan_peak_bytes"] > 0 for r in train.values()
    )
    assert json.loads((tmp_path / "rows.json").read_text()) == json.loads(json.dumps(rows))
