"""``trainer.precision: auto`` and the one warning for a bf16 that is slower than fp32 on this CPU."""

from __future__ import annotations

import logging

import pytest
import torch

from gpa_adapt import precision as prec
from gpa_adapt.errors import ConfigError
from gpa_adapt.recipe import load_recipe

SLOW = prec.Bf16Cost(fp32_seconds=0.1, bf16_seconds=0.55, native=False)
FAST = prec.Bf16Cost(fp32_seconds=0.1, bf16_seconds=0.05, native=True)


@pytest.fixture
def cpu(monkeypatch):
    """A CPU whose bf16 cost and capability the test sets; the once-per-process memory is reset."""
    monkeypatch.setattr(prec, "_warned", set())

    def set_cpu(cost: prec.Bf16Cost) -> None:
        monkeypatch.setattr(prec, "cpu_bf16_cost", lambda: cost)
        monkeypatch.setattr(prec, "cpu_has_native_bf16", lambda: cost.native)

    return set_cpu


def test_auto_picks_fp32_on_a_cpu_without_native_bf16(cpu):
    cpu(SLOW)
    assert prec.resolve_precision("auto", "cpu")[0] == "32-true"
    cpu(FAST)
    assert prec.resolve_precision("auto", "cpu")[0] == "bf16-mixed"
    assert prec.resolve_precision("bf16-mixed", "cpu") == ("bf16-mixed", "")  # explicit is kept
    assert prec.resolve_precision(None, "cpu")[0] == "32-true"


def test_auto_on_a_gpu_is_bf16(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: False)
    assert prec.resolve_precision("auto", "cuda")[0] == "16-mixed"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    assert prec.resolve_precision("auto", "cuda")[0] == "bf16-mixed"
    assert prec.device_of_accelerator("gpu") == "cuda"


def test_slow_bf16_warns_once_with_the_measured_cost(cpu, caplog):
    cpu(SLOW)
    with caplog.at_level(logging.WARNING, logger="gpa_adapt.precision"):
        for _ in range(3):
            assert prec.warn_if_bf16_is_slow("bf16-mixed", "cpu", "fit") is SLOW
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1
    assert "5.50x" in lines[0] and "550 ms" in lines[0] and "trainer.precision=32-true" in lines[0]
    assert prec.warn_if_bf16_is_slow("32-true", "cpu", "fit") is None
    cpu(FAST)
    caplog.clear()
    prec.warn_if_bf16_is_slow("bf16-mixed", "cpu", "predict")
    assert not caplog.records


def test_the_measurement_is_real_and_leaves_the_random_state_alone():
    state = torch.get_rng_state()
    cost = prec.cpu_bf16_cost.__wrapped__(tokens=16, width=64, heads=4)
    assert cost.fp32_seconds > 0 and cost.bf16_seconds > 0
    assert torch.equal(torch.get_rng_state(), state)


def test_inference_autocast_runs_the_recipe_precision(cpu):
    cpu(FAST)
    x = torch.randn(4, 8)
    w = torch.randn(8, 8)
    with prec.inference_autocast("bf16-mixed", torch.device("cpu")) as used:
        assert used == "bf16-mixed" and (x @ w).dtype == torch.bfloat16
    with prec.inference_autocast("32-true", torch.device("cpu")) as used:
        assert used == "32-true" and (x @ w).dtype == torch.float32
    with prec.inference_autocast("16-mixed", torch.device("cpu")) as used:
        assert used == "32-true"  # no float16 autocast on a CPU


def test_recipe_precision_is_checked():
    assert load_recipe("kitti").trainer.precision == "auto"
    with pytest.raises(ConfigError, match=r"trainer.precision.*did you mean 'bf16-mixed'"):
        load_recipe("tiny", ["trainer.precision=bf16-mixd"])


def test_fit_warns_about_a_slow_bf16_and_records_the_precision(cpu, caplog, tmp_path):
    from gpa_adapt.adapt import fit

    cpu(SLOW)
    with caplog.at_level(logging.WARNING, logger="gpa_adapt.precision"):
        summary = fit("tiny", tmp_path / "run", say=lambda _: None)
    assert summary["precision"] == "32-true"
    assert not [r for r in caplog.records if r.name == "gpa_adapt.precision"]
    lines = []
    recipe = load_recipe("tiny", ["trainer.precision=auto", "trainer.max_steps=1"])
    summary = fit(recipe, tmp_path / "auto", say=lines.append)
    assert summary["precision"] == "32-true"
    assert any(line.startswith("precision: 32-true (auto: this CPU has no native bf16") for line in lines)
    recipe = load_recipe("tiny", ["trainer.precision=bf16-mixed", "trainer.max_steps=1"])
    with caplog.at_level(logging.WARNING, logger="gpa_adapt.precision"):
        summary = fit(recipe, tmp_path / "bf16", say=lambda _: None)
    assert summary["precision"] == "bf16-mixed"
    warned = [r.getMessage() for r in caplog.records if r.name == "gpa_adapt.precision"]
    assert len(warned) == 1 and warned[0].startswith("fit: trainer.precision=bf16-mixed on this CPU is slow")
