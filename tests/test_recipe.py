"""Recipe loading: inheritance, overrides, schema validation with suggestions."""

from __future__ import annotations

from pathlib import Path

import pytest

from gpa_adapt.errors import ConfigError
from gpa_adapt.recipe import list_recipes, load_recipe, recipe_path, recipe_to_yaml

SHIPPED = ("base", "kitti", "boreas", "urban", "demo", "tiny")


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_recipes_load_and_validate(name):
    recipe = load_recipe(name)
    assert recipe.backbone.init in ("full", "heads", "attention", "dino")
    assert name in list_recipes()


def test_ablation_recipes_are_listed_and_load():
    ablations = [n for n in list_recipes() if n.startswith("ablations/")]
    for name in ablations:
        load_recipe(name)


def test_inheritance_merges_parents_in_order_then_file(tmp_path):
    _write(tmp_path / "one.yaml", "seed: 1\noptim: {lr: 0.5, warmup_steps: 7}\n")
    _write(tmp_path / "two.yaml", "defaults: [one]\nseed: 2\noptim: {lr: 0.25}\n")
    child = _write(tmp_path / "child.yaml", "defaults: [two, base]\nheads: {min_depth: 0.5}\n")
    recipe = load_recipe(child)
    # base comes after two: its seed/lr/warmup win over the chain one -> two
    base = load_recipe("base")
    assert recipe.seed == base.seed
    assert recipe.optim.lr == base.optim.lr
    assert recipe.heads.min_depth == 0.5
    only_two = load_recipe(tmp_path / "two.yaml")
    assert (only_two.seed, only_two.optim.lr, only_two.optim.warmup_steps) == (2, 0.25, 7)


def test_dotlist_overrides_win(tmp_path):
    recipe = load_recipe("tiny", ["trainer.max_steps=7", "optim.lr=0.003", "freeze.train=[camera_head]"])
    assert recipe.trainer.max_steps == 7
    assert recipe.optim.lr == pytest.approx(0.003)
    assert recipe.freeze.train == ["camera_head"]


def test_unknown_key_names_key_and_suggests(tmp_path):
    bad = _write(tmp_path / "bad.yaml", "defaults: [base]\noptim:\n  warmup_step: 3\n")
    with pytest.raises(ConfigError, match=r"optim\.warmup_step.*did you mean 'warmup_steps'"):
        load_recipe(bad)
    with pytest.raises(ConfigError, match=r"'headz'.*did you mean 'heads'"):
        load_recipe("base", ["headz.mode=gpa"])


def test_unknown_trainer_key_is_checked_against_lightning_signature():
    with pytest.raises(ConfigError, match=r"trainer\.max_step\b.*did you mean 'max_steps'"):
        load_recipe("tiny", ["trainer.max_step=3"])


def test_bad_value_and_bad_choice_name_the_key():
    with pytest.raises(ConfigError, match=r"optim\.lr"):
        load_recipe("base", ["optim.lr=fast"])
    with pytest.raises(ConfigError, match=r"backbone\.init.*did you mean 'heads'"):
        load_recipe("base", ["backbone.init=head"])
    with pytest.raises(ConfigError, match=r"min_depth"):
        load_recipe("base", ["heads.min_depth=200"])
    with pytest.raises(ConfigError, match=r"key\.path=value"):
        load_recipe("base", ["trainer.max_steps"])


def test_inheritance_loop_and_missing_parent(tmp_path):
    _write(tmp_path / "a.yaml", "defaults: [b]\n")
    _write(tmp_path / "b.yaml", "defaults: [a]\n")
    with pytest.raises(ConfigError, match="loop"):
        load_recipe(tmp_path / "a.yaml")
    with pytest.raises(ConfigError, match="did you mean 'boreas'"):
        recipe_path("borreas")


def test_resolved_yaml_round_trips(tmp_path):
    recipe = load_recipe("demo", ["trainer.max_steps=3"])
    saved = _write(tmp_path / "config.yaml", recipe_to_yaml(recipe))
    assert load_recipe(saved) == recipe


def test_threads_key_is_validated_and_applied(tmp_path):
    import torch

    from gpa_adapt.cli import main

    before = torch.get_num_threads()
    try:
        assert main(["fit", "--recipe", "tiny", "--out", str(tmp_path / "bad"), "threads=0"]) == 2
        assert main(["fit", "--recipe", "tiny", "--out", str(tmp_path / "ok"), "threads=1"]) == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_an_override_whose_value_is_not_yaml_is_a_config_error_naming_it():
    bad = "optim.groups=[{params:[aggregator.*],lr_scale:0.1}]"
    with pytest.raises(ConfigError, match=r"override 'optim\.groups=.*not valid YAML"):
        load_recipe("tiny", ["trainer.max_steps=3", bad])
    good = load_recipe("tiny", ["optim.groups=[{params: [aggregator.*], lr_scale: 0.1}]"])
    assert good.optim.groups[0].params == ["aggregator.*"] and good.optim.groups[0].lr_scale == 0.1
