"""The examples run (quick settings: random tiny network, tiny images, two steps)."""

from __future__ import annotations

import math

import pytest

from repo_scripts import load_script


def _load(name: str):
    return load_script(f"examples/{name}.py")


def test_adapt_with_python(tmp_path):
    metrics = _load("adapt_with_python").main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / "adapted.safetensors").is_file()
    assert metrics["num_poses"] == 8 and math.isfinite(metrics["ate.rmse"])


def test_custom_loss_term():
    logged = _load("custom_loss_term").main(["--quick"])
    assert logged["train/mean_depth_prior"] > 0
    assert math.isfinite(logged["train/loss"])


@pytest.mark.parametrize("name", ["adapt_with_python", "custom_loss_term"])
def test_examples_have_a_main_and_a_docstring(name):
    module = _load(name)
    assert callable(module.main) and module.__doc__
