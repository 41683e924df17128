"""The ``gpa-adapt`` command end to end on the tiny recipe (a few CPU steps)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from gpa_adapt.adapt import GPAModule
from gpa_adapt.cli import main

FAST = ["trainer.max_steps=2"]


def _fit(out: Path, *extra: str) -> int:
    return main(["fit", "--recipe", "tiny", "--out", str(out), *FAST, *extra])


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "tiny"
    assert _fit(out) == 0
    return out


def test_fit_writes_the_run_folder(tiny_run):
    for name in (
        "config.yaml",
        "summary.json",
        "adapted.safetensors",
        "checkpoints/last.ckpt",
        "logs/metrics.csv",
        "report.html",
    ):
        assert (tiny_run / name).is_file(), name
    summary = json.loads((tiny_run / "summary.json").read_text())
    assert summary["global_step"] == 2
    assert summary["checkpoint"] == str(tiny_run / "adapted.safetensors")
    header = (tiny_run / "logs" / "metrics.csv").read_text().splitlines()[0]
    for column in ("train/loss", "train/photo", "train/geo", "train/smooth", "train/skipped_steps"):
        assert column in header


def test_frozen_parameters_do_not_change_during_fit(tiny_run):
    source = GPAModule.from_backbone("preset:tiny", "tiny")  # same seed -> same starting weights
    adapted = GPAModule.from_exported(tiny_run / "adapted.safetensors")
    start, end = source.model.state_dict(), adapted.model.state_dict()
    trainable = set(source.trainable_names)
    frozen = [k for k in start if k not in trainable]
    assert frozen and all(torch.equal(start[k], end[k]) for k in frozen)
    assert any(not torch.equal(start[k], end[k]) for k in trainable)


def test_refuses_to_reuse_a_run_folder_without_resume(tiny_run, capsys):
    assert _fit(tiny_run) == 2
    err = capsys.readouterr().err.strip()
    assert "--resume" in err and len(err.splitlines()) == 1


def test_resume_continues_to_the_same_step_and_optimizer_state(tmp_path):
    interrupted, straight = tmp_path / "a", tmp_path / "b"
    # stop on an epoch boundary (the resumed run then draws the same windows) with a learning rate that
    # does not depend on max_steps (a cosine over 2 steps differs from one over 4)
    epoch = ["data.windows_per_epoch=2", "optim.min_lr_ratio=1.0", "optim.warmup_steps=0"]
    assert _fit(interrupted, *epoch) == 0
    assert (
        main(
            ["fit", "--recipe", "tiny", "--out", str(interrupted), "--resume", "trainer.max_steps=4", *epoch]
        )
        == 0
    )
    assert main(["fit", "--recipe", "tiny", "--out", str(straight), "trainer.max_steps=4", *epoch]) == 0
    a = torch.load(interrupted / "checkpoints" / "last.ckpt", weights_only=False)
    b = torch.load(straight / "checkpoints" / "last.ckpt", weights_only=False)
    assert a["global_step"] == b["global_step"] == 4
    opt_a, opt_b = a["optimizer_states"][0], b["optimizer_states"][0]
    assert opt_a["param_groups"][0]["lr"] == pytest.approx(opt_b["param_groups"][0]["lr"])
    assert opt_a["state"].keys() == opt_b["state"].keys()
    for key, state in opt_b["state"].items():
        # AdamW continued from the restored moments: 4 updates, not 2 (a restart would show 2)
        assert float(opt_a["state"][key]["step"]) == float(state["step"]) == 4
        assert opt_a["state"][key]["exp_avg"].shape == state["exp_avg"].shape


def test_ddp_two_cpu_processes(tmp_path):
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "gpa_adapt.cli", "fit", "--recipe", "tiny", "--out", str(out), *FAST]
    cmd += ["trainer.strategy=ddp", "trainer.devices=2", "trainer.accelerator=cpu"]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    ckpt = torch.load(out / "checkpoints" / "last.ckpt", weights_only=False)
    assert ckpt["global_step"] == 2
    assert json.loads((out / "summary.json").read_text())["global_step"] == 2


def test_predict_and_export_from_the_run(tiny_run, tmp_path):
    pred = tmp_path / "pred"
    spec = "synth:clear?frames=5&seed=2&size=28x56"
    checkpoint = str(tiny_run / "adapted.safetensors")
    assert main(["predict", "--checkpoint", checkpoint, "--sequence", spec, "--out", str(pred)]) == 0
    poses = (pred / "poses.txt").read_text().splitlines()
    assert len(poses) == 5 and len(poses[0].split()) == 12
    exported = tmp_path / "from_ckpt.safetensors"
    last = str(tiny_run / "checkpoints" / "last.ckpt")
    assert main(["export", "--checkpoint", last, "--out", str(exported)]) == 0
    a = GPAModule.from_exported(exported).model.state_dict()
    b = GPAModule.from_exported(checkpoint).model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in b)
    assert main(["export", "--checkpoint", last, "--out", str(exported)]) == 2


def test_eval_command_prints_metrics(tmp_path, capsys):
    gt = tmp_path / "gt.txt"
    est = tmp_path / "est.txt"
    rows_gt, rows_est = [], []
    for i in range(6):
        x = float(i)
        rows_gt.append(f"1 0 0 {x} 0 1 0 0 0 0 1 {0.1 * i * i}")
        rows_est.append(f"1 0 0 {2 * x} 0 1 0 0 0 0 1 {0.2 * i * i}")  # the same path at twice the scale
    gt.write_text("\n".join(rows_gt) + "\n")
    est.write_text("\n".join(rows_est) + "\n")
    assert main(["eval", "--gt", str(gt), "--est", str(est), "--json"]) == 0
    results = json.loads(capsys.readouterr().out)
    assert results["ate.rmse"] == pytest.approx(0.0, abs=1e-6)
    assert results["ate.scale"] == pytest.approx(0.5, rel=1e-6)


def test_eval_scores_a_baseline_on_a_sequence(tmp_path, capsys):
    from gpa_adapt.geometry import so3_exp
    from gpa_adapt.synth import render_sequence, write_kitti
    from gpa_adapt.trajectory_io import write_kitti as write_poses

    folder = write_kitti(render_sequence("clear", 10, size=(24, 72), seed=1), tmp_path / "data")
    # ground truth a constant-velocity camera drives exactly: tilted, along its own optical axis
    R = so3_exp(torch.tensor([0.1, -0.7, 0.2], dtype=torch.float64))
    gt = torch.eye(4, dtype=torch.float64).repeat(10, 1, 1)
    gt[:, :3, :3] = R
    gt[:, :3, 3] = torch.tensor([4.0, -1.0, 9.0]) + 1.3 * torch.arange(10.0)[:, None] * R[:, 2]
    straight, curved = tmp_path / "straight.txt", tmp_path / "curved.txt"
    write_poses(straight, gt)
    gt[:, 0, 3] += 0.1 * torch.arange(10.0) ** 2
    write_poses(curved, gt)
    sequence = f"kitti:{folder}"
    scores = []
    for path in (straight, curved):
        args = [
            "eval",
            "--gt",
            str(path),
            "--baseline",
            "constant_velocity",
            "--sequence",
            sequence,
            "--json",
        ]
        assert main(args) == 0
        scores.append(json.loads(capsys.readouterr().out)["ate.rmse"])
    assert scores[0] < 1e-6 and scores[1] > 0.3
    write_poses(tmp_path / "short.txt", gt[:7])
    bad = [
        "eval",
        "--gt",
        str(tmp_path / "short.txt"),
        "--baseline",
        "constant_velocity",
        "--sequence",
        sequence,
    ]
    assert main(bad) == 2
    assert "has 7 poses but sequence" in capsys.readouterr().err


def test_usage_and_input_errors_exit_2_without_traceback(capsys):
    with pytest.raises(SystemExit) as usage:
        main(["fit"])
    assert usage.value.code == 2
    capsys.readouterr()
    assert main(["fit", "--recipe", "tinyy", "--out", "unused"]) == 2
    err = capsys.readouterr().err
    assert "did you mean 'tiny'" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert main(["fit", "--recipe", "tiny", "--out", "unused", "trainer.max_step=3"]) == 2
    assert "did you mean 'max_steps'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as bad_size:
        main(["synth", "out", "--size", "416"])
    assert bad_size.value.code == 2


def test_list_terms_and_recipes(capsys):
    assert main(["list-terms"]) == 0
    terms = capsys.readouterr().out.split()
    assert {"photo", "geo", "smooth", "conf"} <= set(terms)
    assert main(["recipes"]) == 0
    assert {"base", "demo", "kitti", "tiny"} <= set(capsys.readouterr().out.split())


def test_help_on_every_command(capsys):
    for command in ("fit", "validate", "predict", "eval", "export", "synth", "list-terms", "recipes"):
        with pytest.raises(SystemExit) as done:
            main([command, "--help"])
        assert done.value.code == 0
        assert "usage: gpa-adapt" in capsys.readouterr().out


def test_validate_reports_the_objective(tiny_run, capsys):
    checkpoint = str(tiny_run / "adapted.safetensors")
    out = tiny_run / "validate"
    capsys.readouterr()
    assert main(["validate", "--recipe", "tiny", "--checkpoint", checkpoint, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    results = json.loads(printed[printed.rindex("\n[") :])
    assert results[0]["val/loss"] > 0 and "val/photo" in results[0]


def test_synth_writes_a_kitti_sequence_that_opens(tmp_path, capsys):
    from gpa_adapt.data import open_sequence

    argv = ["synth", str(tmp_path), "--preset", "urban", "--frames", "3", "--size", "28x56", "--seed", "3"]
    assert main([*argv, "--route", "curves"]) == 0
    sequence = open_sequence(f"kitti:{tmp_path / 'sequences' / '00'}")
    assert len(sequence) == 3 and tuple(sequence.frame(0).shape) == (3, 28, 56)  # --size is HxW
    assert sequence.gt_poses is not None
    from gpa_adapt.commands.synth import SYNTH_ROUTES
    from gpa_adapt.synth import ROUTES

    assert SYNTH_ROUTES == ROUTES
    with pytest.raises(SystemExit):
        main([*argv, "--route", "roundabout"])
    assert "roundabout" in capsys.readouterr().err


def test_predict_with_pose_graph_and_loop_closure(tiny_run, tmp_path):
    checkpoint = str(tiny_run / "adapted.safetensors")
    spec = "synth:clear?frames=12&seed=2&size=28x56"
    for flag, name in (("--optimize", "opt"), ("--loop-closure", "loops")):
        out = tmp_path / name
        argv = ["predict", "--checkpoint", checkpoint, "--sequence", spec, "--out", str(out), "--window", "4"]
        assert main([*argv, flag]) == 0
        assert len((out / "poses.txt").read_text().splitlines()) == 12
    header = (tmp_path / "loops" / "loops.txt").read_text().splitlines()[0]
    assert header.startswith("#") and "frame_i" in header and "accepted" in header
    assert not (tmp_path / "opt" / "loops.txt").exists()
