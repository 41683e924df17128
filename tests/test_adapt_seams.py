"""The seams of the one-path design: the memory plan freezes what training freezes, ``fit``,
``validate`` and the callback report the same numbers, the caller's network is never changed, and the
pre-release names are gone (0.1.0 keeps no deprecation shims)."""

from __future__ import annotations

import copy
import importlib
import json
import sys
import warnings

import lightning.pytorch as pl
import pytest
import torch

from gpa_adapt.adapt import GPAModule, load_module, validate
from gpa_adapt.backbone import VGGTConfig, build_vggt
from gpa_adapt.callbacks import TrajectoryEvalCallback
from gpa_adapt.cli import main
from gpa_adapt.plan import plan_memory
from gpa_adapt.recipe import list_recipes, load_recipe

SPEC = "synth:clear?frames=8&seed=3&size=28x56"
EVAL = [
    f"eval.sequences=[{SPEC}]",
    "eval.window=4",
    "eval.overlap=1",
    "eval.resize=[28,56]",
    "eval.baselines=[]",
]


@pytest.mark.parametrize("name", list_recipes())
def test_plan_and_training_freeze_the_same_parameters(name):
    recipe = load_recipe(name, ["backbone.source=preset:tiny"], check_components=False)
    module = GPAModule.from_backbone("preset:tiny", recipe)
    trained = sum(p.numel() for p in module.model.parameters() if p.requires_grad)
    config = VGGTConfig.preset("tiny").with_heads(["camera", "depth"])
    plan = plan_memory(
        config, list(recipe.freeze.train), frozen=list(recipe.freeze.freeze), window=3, image_hw=(28, 56)
    )
    assert plan.trainable_parameters == trained > 0


def test_fit_validate_and_callback_report_identical_metrics(tmp_path):
    out = tmp_path / "run"
    assert main(["fit", "--recipe", "tiny", "--out", str(out), "trainer.max_steps=2", *EVAL]) == 0
    summary = json.loads((out / "summary.json").read_text())
    name = next(iter(summary["after"]["sequences"]))
    fitted = summary["after"]["sequences"][name]

    recipe = load_recipe("tiny", EVAL)
    module = load_module(out / "adapted.safetensors", EVAL)
    validated = validate(recipe, module, run_dir=tmp_path / "val", say=lambda _: None)["eval"]["sequences"][
        name
    ]

    callback = TrajectoryEvalCallback([SPEC], every_n_steps=0, window=4, overlap=1, resize=(28, 56))
    trainer = pl.Trainer(default_root_dir=tmp_path / "cb", logger=False, enable_progress_bar=False,
                         enable_model_summary=False, accelerator="cpu", callbacks=[callback])  # fmt: skip
    from gpa_adapt.adapt.run import SequenceCache, build_datamodule

    trainer.validate(module, datamodule=build_datamodule(recipe, SequenceCache(), val_from_train=True))
    called = callback.last_results[name]
    for key in ("ate_rmse", "rpe_trans_rmse", "rpe_rot_rmse"):
        assert fitted[key] == pytest.approx(validated[key], rel=1e-9, abs=1e-12)
        assert fitted[key] == pytest.approx(called[key], rel=1e-9, abs=1e-12)


def test_the_callers_network_is_never_modified():
    torch.manual_seed(0)
    full = build_vggt(VGGTConfig.preset("tiny"))  # with point and track heads
    before = copy.deepcopy(full.state_dict())
    heads = {name: getattr(full, name) for name in ("camera_head", "depth_head", "point_head", "track_head")}
    module = GPAModule.from_backbone(full, "tiny", backbone__init="heads")
    assert module.model.point_head is None and module.model.track_head is None
    assert all(getattr(full, name) is head for name, head in heads.items())  # structure untouched
    after = full.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # fresh heads are new tensors
    fresh = dict(module.model.named_parameters())
    assert not torch.equal(
        fresh["camera_head.pose_branch.fc2.weight"], before["camera_head.pose_branch.fc2.weight"]
    )
    shared = "aggregator.frame_blocks.0.attn.qkv.weight"
    assert fresh[shared].data_ptr() == full.state_dict()[shared].data_ptr()  # the rest is shared, not copied
    plain = GPAModule("tiny", model=full)
    assert full.point_head is heads["point_head"] and plain.model.point_head is None


@pytest.mark.parametrize("old", ["gpa_adapt.module", "gpa_adapt.heads", "gpa_adapt.sampling"])
def test_moved_modules_are_gone(old):
    sys.modules.pop(old, None)
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module(old)


def test_old_names_are_gone():
    import gpa_adapt.data
    import gpa_adapt.inference
    import gpa_adapt.metrics
    from gpa_adapt.data import open_sequence, windows
    from gpa_adapt.errors import ConfigError

    assert not hasattr(gpa_adapt.metrics, "reanchor")
    assert not hasattr(gpa_adapt.inference, "backproject")
    with pytest.raises(AttributeError):
        gpa_adapt.data.Sequence  # noqa: B018
    with pytest.raises(ConfigError, match=r"data\.size"):
        load_recipe("tiny", ["data.size=4"])
    with pytest.raises(TypeError, match="size"):
        windows(open_sequence(SPEC), size=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert next(iter(windows(open_sequence(SPEC), window=3)))["images"].shape[0] == 3


def test_adapted_weights_do_not_depend_on_what_was_evaluated_before_training(tmp_path):
    """Baselines and the "before" scores run before training; they must not shift its random state."""
    runs = {}
    for name, extra in (
        ("plain", ["eval.before=false", "eval.baselines=[]"]),
        ("scored", ["eval.before=true", "eval.baselines=[constant_velocity,opencv_vo]"]),
    ):
        out = tmp_path / name
        data = [f"data.train=[{SPEC}]", "data.window=4", "data.resize=[28,56]", "data.windows_per_epoch=3"]
        args = ["fit", "--recipe", "bench", "--out", str(out), "trainer.max_steps=3", *data, *EVAL, *extra]
        assert main(args) == 0
        runs[name] = load_module(out / "adapted.safetensors", EVAL).model.state_dict()
    assert runs["plain"].keys() == runs["scored"].keys()
    assert all(torch.equal(runs["plain"][k], runs["scored"][k]) for k in runs["plain"])


def test_a_fit_that_cannot_move_the_weights_scores_the_unadapted_gpa_reading(tmp_path):
    """With the rate at ~0, "after" (adapted checkpoint, reloaded, chained) equals "before_gpa":
    the adaptation's own path adds nothing to the scores, so every before/after gap is training."""
    from gpa_adapt.adapt import fit

    spec = "synth:clear?route=curves&frames=12&seed=5&size=56x168"
    overrides = [f"data.train=[{spec}]", f"eval.sequences=[{spec}]", "eval.baselines=[]", "eval.plot=false"]
    overrides += ["trainer.max_steps=2", "optim.lr=1e-12", "trainer.enable_progress_bar=false"]
    summary = fit(load_recipe("bench", overrides), tmp_path / "run", say=lambda _: None)
    before, after = summary["before_gpa"], summary["after"]
    assert summary["global_step"] == 2
    assert after["ate_rmse"] == pytest.approx(before["ate_rmse"], rel=1e-5)
    assert after["depth"]["abs_rel"] == pytest.approx(before["depth"]["abs_rel"], rel=1e-5)
    assert summary["before"]["ate_rmse"] != pytest.approx(before["ate_rmse"], rel=1e-3)  # readings differ
