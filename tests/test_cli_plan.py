"""`gpa-adapt plan`: the recipe's memory plan, from a preset or a checkpoint header."""

from __future__ import annotations

from gpa_adapt.adapt.optim import group_parameter_names
from gpa_adapt.adapt.params import trainable_parameters
from gpa_adapt.backbone import VGGTConfig, build_vggt
from gpa_adapt.cli import main
from gpa_adapt.losses import GPALoss
from gpa_adapt.plan import LossShape, plan_memory
from gpa_adapt.recipe import load_recipe


def test_plan_of_the_demo_checkpoint_equals_plan_memory_of_its_config(capsys):
    assert main(["plan", "--recipe", "demo"]) == 0
    printed = capsys.readouterr().out
    recipe = load_recipe("demo")
    config = VGGTConfig.preset("tiny").with_heads(("camera", "depth"))
    names = [n for n, _ in build_vggt(config).named_parameters()]
    trained = trainable_parameters(names, recipe.freeze.train, recipe.freeze.freeze)
    fresh = [n for n in names if n.startswith(("camera_head.", "depth_head."))]  # backbone.init: heads
    groups = [g["names"] for g in group_parameter_names(names, trained, recipe.optim, fresh)]
    loss = GPALoss.from_config(recipe.loss or None)
    assert recipe.trainer.accelerator == "cpu" and printed.startswith("training step on cpu, 32-true")
    expected = plan_memory(
        config,
        list(recipe.freeze.train),
        frozen=list(recipe.freeze.freeze),
        window=recipe.data.window,
        image_hw=tuple(recipe.data.resize),
        batch_size=recipe.data.batch_size,
        precision=recipe.trainer.precision,
        checkpointing=recipe.optim.activation_checkpointing,
        device="cpu",
        optimizer_groups=groups,
        loss=LossShape.of(loss.pairs(recipe.data.window)),
        reverse_pass="poses_reverse" in loss.requires,  # the paper's cycle term
    )
    assert expected.breakdown["time-reversed pass"] > 0 and expected.held_in_backward > 0
    assert expected.breakdown["loss"] > 0
    assert printed.strip() == expected.format().strip()


def test_plan_for_vggt_1b_scales_with_window_and_checkpointing(capsys):
    def peak(*overrides: str) -> str:
        assert main(["plan", "--recipe", "kitti", "--preset", "vggt-1b", *overrides]) == 0
        return capsys.readouterr().out

    plain = peak("optim.activation_checkpointing=false")
    assert "trainable parameters" in plain and "peak" in plain
    assert plain != peak("optim.activation_checkpointing=true")
    assert plain != peak("optim.activation_checkpointing=false", "data.window=4")


def test_plan_without_a_checkpoint_names_the_source_and_the_fix(capsys):
    assert main(["plan", "--recipe", "kitti", "backbone.source=/nowhere/vggt.safetensors"]) == 2
    err = capsys.readouterr().err
    assert "/nowhere/vggt.safetensors" in err and "--preset vggt-1b" in err


def test_plan_for_a_budget_names_the_longest_window_at_each_size(capsys):
    from gpa_adapt.plan_fit import plan_recipe

    assert main(["plan", "--recipe", "kitti", "--preset", "vggt-1b", "--memory", "24GiB"]) == 0
    out = capsys.readouterr().out
    assert "memory budget 25.77 GB (24.00 GiB)" in out and "training step on cuda, bf16-mixed" in out
    rows = {line.split()[0]: line.split() for line in out.splitlines() if line[:3].isdigit()}
    assert next(iter(rows)) == "518x518" and "154x518" in rows
    recipe = load_recipe("kitti")
    budget = 24 * 2**30
    for size, row in rows.items():
        hw = tuple(int(v) for v in size.split("x"))
        window = int(row[1])
        fits = plan_recipe(recipe, preset="vggt-1b", window=window, image_hw=hw).peak
        over = plan_recipe(recipe, preset="vggt-1b", window=window + 1, image_hw=hw).peak
        assert fits <= budget < over, (size, window)  # the longest, not just one that fits
        assert f"{fits / 2**30:.2f}" == row[2]
    assert int(rows["154x518"][1]) > int(rows["518x518"][1])
    # freezing more lets a longer window fit at the recipe's size
    other = {
        line.split(":")[0].strip(): int(line.split()[-1])
        for line in out.splitlines()
        if "freeze.train=" in line
    }
    heads_only = other["freeze.train=[camera_head,depth_head]"]
    assert (
        heads_only
        > other["freeze.train=[aggregator.global_blocks.*,camera_head,depth_head]"]
        > int(rows["518x518"][1])
    )


def test_plan_for_a_budget_too_small_and_for_this_cpu(capsys):
    assert main(["plan", "--recipe", "kitti", "--preset", "vggt-1b", "--memory", "8GiB"]) == 0
    out = capsys.readouterr().out
    assert "518x518         none" in out and "it does not fit" in out
    assert (
        main(
            [
                "plan",
                "--recipe",
                "kitti",
                "--preset",
                "vggt-1b",
                "--device",
                "cpu",
                "trainer.precision=32-true",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert out.startswith("training step on cpu, 32-true") and "optimizer step" in out


def test_inference_plan_follows_the_recipe_precision_and_device(capsys, monkeypatch):
    from gpa_adapt import precision

    assert main(["plan", "--inference", "--recipe", "tiny", "--window", "4", "--size", "28x56"]) == 0
    assert "inference window 4 frames at 28x56, 32-true, no grad" in capsys.readouterr().out
    monkeypatch.setattr(precision, "cpu_has_native_bf16", lambda: False)
    argv = ["plan", "--inference", "--preset", "vggt-1b", "--window", "4", "--precision", "auto"]
    assert main([*argv, "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("precision: 32-true (auto: this CPU has no native bf16")
    assert "inference window 4 frames at 154x518, 32-true" in out
    assert main(argv) == 0  # for a GPU: bf16
    assert "154x518, bf16-mixed, no grad" in capsys.readouterr().out
