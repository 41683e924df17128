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
    train = {(r["trainable"], r["checkpointing"], r["image"]): r for r in rows if r["kind"] == "train"}
    assert set(train) == {
        ("heads", False, "42x28"),
        ("heads+global", False, "42x28"),
        ("full", False, "42x28"),
        ("full", True, "42x28"),
        ("kitti recipe", True, "42x42"),
        ("kitti recipe", True, "42x28"),
    }
    recipe_rows = [r for r in train.values() if r["trainable"] == "kitti recipe"]
    assert all(r["frames"] == 4 and r["precision"] == "32-true" for r in recipe_rows)
    assert all(
        r["loss"] == "GPALoss" and r["step_s"] > 0 and r["plan_peak_bytes"] > 0 for r in train.values()
    )
    assert json.loads((tmp_path / "rows.json").read_text()) == json.loads(json.dumps(rows))
