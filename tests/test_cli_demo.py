"""The README's main job: ``gpa-adapt fit --recipe demo`` (before/after ATE and baselines on a snowy turn)."""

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
    assert set(summary["baselines"]) == {"constant_velocity", "opencv_vo"}
    assert summary["before_gpa"]["ate_rmse"] >= 0
    for phase in ("before", "after"):
        assert summary[phase]["ate_rmse"] >= 0 and summary[phase]["rpe_trans_rmse"] >= 0
        assert (out / f"{phase}_{next(iter(summary[phase]['sequences']))}.png").is_file()
    assert summary["checkpoint"].endswith("adapted.safetensors")


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="issue 20 is open: on this snowy turning target (a domain the packaged stand-in was not "
    "pre-trained on) the bench recipe, chosen on the whole suite, makes the trajectory worse (before "
    "2.68 m VGGT reading, 2.53 m GPA reading; after 2.73 m) and constant velocity (2.10 m) is better; "
    "strict, so the day it passes the marker has to go",
)
def test_demo_adaptation_beats_before_and_constant_velocity(tmp_path):
    """The full demo recipe on its fixed target (a 90-degree junction turn with speed changes): the
    adapted trajectory must beat both unadapted readings and the constant-velocity baseline."""
    out = tmp_path / "demo"
    assert main(["fit", "--recipe", "demo", "--out", str(out), "trainer.enable_progress_bar=false"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    after = summary["after"]["ate_rmse"]
    assert after < summary["before"]["ate_rmse"]
    assert after < summary["before_gpa"]["ate_rmse"]
    assert after < summary["baselines"]["constant_velocity"]["ate_rmse"]
