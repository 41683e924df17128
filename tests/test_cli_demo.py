"""The README's main job: ``gpa-adapt fit --recipe demo`` (before/after ATE on snowy streets)."""

from __future__ import annotations

import json

import pytest

from gpa_adapt.cli import main

SHORT = "synth:snow?frames=10&seed=7&size=56x168&stops=0"


def test_demo_pipeline_reports_before_and_after(tmp_path):
    """Reduced demo: short target clip, three steps; checks the report, plots and checkpoint."""
    out = tmp_path / "demo"
    overrides = [f"data.train=[{SHORT}]", f"eval.sequences=[{SHORT}]", "trainer.max_steps=3"]
    overrides += ["data.windows_per_epoch=3", "trainer.enable_progress_bar=false"]
    assert main(["fit", "--recipe", "demo", "--out", str(out), *overrides]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for phase in ("before", "after"):
        assert summary[phase]["ate_rmse"] >= 0 and summary[phase]["rpe_trans_rmse"] >= 0
        assert (out / f"{phase}_{next(iter(summary[phase]['sequences']))}.png").is_file()
    assert summary["checkpoint"].endswith("adapted.safetensors")


@pytest.mark.slow
def test_demo_adaptation_reduces_ate(tmp_path):
    """The full demo recipe on its fixed seed: adaptation must lower ATE on the target domain by 10 %+.

    Measured 3.45 m -> 0.93 m (1 torch thread) and 0.94 m (2 threads); the margin leaves room for
    thread-count and platform noise while still failing on a no-op or harmful adaptation.
    """
    out = tmp_path / "demo"
    assert main(["fit", "--recipe", "demo", "--out", str(out), "trainer.enable_progress_bar=false"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["after"]["ate_rmse"] < 0.9 * summary["before"]["ate_rmse"]
