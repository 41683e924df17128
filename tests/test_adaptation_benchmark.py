"""``benchmarks/adaptation.py``: every Table IV ablation becomes loss overrides of the bench recipe."""

from __future__ import annotations

from pathlib import Path

import pytest

from gpa_adapt.losses import GPALoss
from gpa_adapt.recipe import load_recipe
from repo_scripts import load_script


@pytest.fixture(scope="module")
def benchmark():
    return load_script("benchmarks/adaptation.py")


def fake_pool(scheduled: list[dict], score):
    """A stand-in for ProcessPoolExecutor: records the jobs and answers each with ``score(job)``."""

    class Pool:
        def __init__(self, *args, **kwargs):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def map(self, fn, jobs):
            scheduled.extend(jobs)
            return [{**job, "seconds": 0.0, **score(job)} for job in jobs]

    return Pool


def fingerprint(loss: GPALoss) -> str:
    """The objective a GPALoss computes: terms with weights and plain options, sampling, aggregation."""

    def plain(module) -> dict:
        return {k: v for k, v in vars(module).items() if isinstance(v, bool | int | float | str)}

    terms = {name: (loss.weights[name], plain(term)) for name, term in loss.terms.items()}
    return repr((terms, loss.sampling, type(loss.aggregator).__name__, plain(loss.aggregator)))


def test_every_paper_ablation_changes_the_bench_loss(benchmark):
    full = fingerprint(GPALoss.from_config(dict(load_recipe("bench").loss)))
    seen = set()
    for name in benchmark.PAPER_TABLE_IV:
        overrides = benchmark.ablation_overrides(name)
        assert overrides and all(o.startswith("loss.") for o in overrides), (name, overrides)
        recipe = load_recipe("bench", overrides)
        ablated = fingerprint(GPALoss.from_config(dict(recipe.loss)))
        assert ablated != full, name
        seen.add(ablated)
    assert len(seen) == len(benchmark.PAPER_TABLE_IV)  # ten different objectives


def test_table4_only_schedules_no_table2_runs(benchmark, monkeypatch, capsys, tmp_path):
    scheduled: list[dict] = []
    monkeypatch.setattr(benchmark, "ProcessPoolExecutor", fake_pool(scheduled, lambda job: {"after": 1.0}))
    monkeypatch.setattr(benchmark, "KITTI_CLIP", Path("/nonexistent"))
    out = tmp_path / "t4.json"
    assert benchmark.main(["--only", "table4", "--json", str(out)]) == 0
    kinds = {job["kind"] for job in scheduled}
    assert kinds == {"table4"}
    assert len(scheduled) == len(benchmark.PAPER_TABLE_IV) * len(benchmark.PRESETS) * len(benchmark.ROUTES)
    assert "rank correlation with the paper" in capsys.readouterr().out


def test_later_seeds_run_apart_and_merge_into_one_report(benchmark, monkeypatch, capsys, tmp_path):
    """Seeds 1-2 in a second sitting add to seed 0's runs; the report counts wins per baseline."""
    scheduled: list[dict] = []

    def score(job: dict) -> dict:
        clear = job["target"].startswith("clear/")
        run = {"after": (1.0 if clear else 3.0) + 0.1 * job["seed"]}
        if job["score_before"]:
            run |= {"before": 2.0, "before_gpa": 2.0, "constant_velocity": 1.5, "opencv_vo": 0.5}
        return run

    monkeypatch.setattr(benchmark, "ProcessPoolExecutor", fake_pool(scheduled, score))
    monkeypatch.setattr(benchmark, "KITTI_CLIP", Path("/nonexistent"))
    first, later = tmp_path / "s0.json", tmp_path / "s12.json"
    assert benchmark.main(["--only", "suite", "--seeds", "1", "--json", str(first)]) == 0
    assert benchmark.main(["--only", "suite", "--seeds", "2", "--first-seed", "1", "--json", str(later)]) == 0
    seeds_scored_before = {job["seed"] for job in scheduled if job["score_before"]}
    assert seeds_scored_before == {0}
    assert sorted({job["seed"] for job in scheduled}) == [0, 1, 2]
    capsys.readouterr()
    assert benchmark.main(["--report", str(first), str(later)]) == 0
    out = capsys.readouterr().out
    assert "1.100 ± 0.100" in out  # clear targets: seeds 0, 1, 2 merged
    targets = len(benchmark.PRESETS) * len(benchmark.ROUTES)
    assert f"< before on 2 of {targets} targets" in out
    assert "< constant velocity on 2" in out and "< OpenCV VO on 0" in out


def test_suite_reports_depth_next_to_the_trajectory(benchmark, monkeypatch, capsys, tmp_path):
    """A run's depth AbsRel is reported per target and counted against the unadapted network's."""

    def score(job: dict) -> dict:
        snow = job["target"].startswith("snow/")
        run = {"after": 1.0, "after_abs_rel": 0.20 if snow else 0.40 + 0.02 * job["seed"]}
        if job["score_before"]:
            run |= {"before": 2.0, "before_gpa": 2.0, "before_abs_rel": 0.30, "before_gpa_abs_rel": 0.30}
        return run

    monkeypatch.setattr(benchmark, "ProcessPoolExecutor", fake_pool([], score))
    monkeypatch.setattr(benchmark, "KITTI_CLIP", Path("/nonexistent"))
    assert benchmark.main(["--only", "suite", "--seeds", "2", "--json", str(tmp_path / "d.json")]) == 0
    out = capsys.readouterr().out
    assert "depth AbsRel, median-scaled" in out
    assert "0.410 ± 0.014" in out  # seeds 0 and 1 of a non-snow target
    mean_row = next(line for line in out.splitlines() if line.startswith("mean (8 targets)"))
    assert [float(v) for v in mean_row.split()[3:]] == pytest.approx([0.30, 0.30, 0.3575], abs=6e-4)
    assert f"adapted depth (mean over seeds) < before on 2 of {len(benchmark.PRESETS) * 2} targets" in out


def test_run_one_keeps_the_depth_metrics_of_the_summary(benchmark, monkeypatch):
    """``run_one`` copies each reading's ATE and depth AbsRel from the fit summary."""
    import torch

    import gpa_adapt.adapt

    summary = {
        "before": {"ate_rmse": 2.0, "depth": {"abs_rel": 0.3}},
        "after": {"ate_rmse": 1.0, "depth": {"abs_rel": 0.2}},
        "baselines": {"constant_velocity": {"ate_rmse": 1.5}},
    }
    monkeypatch.setattr(gpa_adapt.adapt, "fit", lambda recipe, out, say: summary)
    job = {"recipe": "bench", "threads": torch.get_num_threads(), "overrides": []}
    job |= {"spec": "synth:clear?frames=8", "seed": 0, "score_before": True}
    job["baselines"] = ["constant_velocity"]
    out = benchmark.run_one(job)
    assert out["after"] == 1.0 and out["after_abs_rel"] == 0.2 and out["before_abs_rel"] == 0.3
    assert out["constant_velocity"] == 1.5 and "before_gpa_abs_rel" not in out


def test_a_loss_scale_renders_synthetic_training_targets_at_that_multiple(benchmark):
    spec = "synth:snow?route=junctions&frames=60&seed=5031&size=56x168"
    assert benchmark.training_spec(spec, ["data.loss_scale=2"]) == spec.replace("56x168", "112x336")
    assert benchmark.training_spec(spec, ["optim.lr=1e-5"]) == spec
    # a real sequence keeps its files; its native resolution is what the larger data.resize reads
    assert benchmark.training_spec("kitti:/data/06", ["data.loss_scale=3"]) == "kitti:/data/06"
