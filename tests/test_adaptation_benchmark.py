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


def fingerprint(loss: GPALoss) -> str:
    """The objective a GPALoss computes: terms with weights and plain options, sampling, aggregation."""

    def plain(module) -> dict:
        return {k: v for k, v in vars(module).items() if isinstance(v, bool | int | float | str)}

    terms = {name: (loss.weights[name], plain(term)) for name, term in loss.terms.items()}
    return repr((terms, loss.sampling, type(loss.aggregator).__name__, plain(loss.aggregator)))


def test_every_paper_ablation_changes_the_bench_loss(benchmark):
    full = fingerprint(GPALoss())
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
    scheduled = []

    class Pool:
        def __init__(self, *args, **kwargs):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def map(self, fn, jobs):
            scheduled.extend(jobs)
            return [{**job, "after": 1.0, "seconds": 0.0} for job in jobs]

    monkeypatch.setattr(benchmark, "ProcessPoolExecutor", Pool)
    monkeypatch.setattr(benchmark, "KITTI_CLIP", Path("/nonexistent"))
    out = tmp_path / "t4.json"
    assert benchmark.main(["--only", "table4", "--json", str(out)]) == 0
    kinds = {job["kind"] for job in scheduled}
    assert kinds == {"table4"}
    assert len(scheduled) == len(benchmark.PAPER_TABLE_IV) * len(benchmark.PRESETS) * len(benchmark.ROUTES)
    assert "rank correlation with the paper" in capsys.readouterr().out
