"""``benchmarks/stand_in_diagnosis.py --quick`` runs, and the GPA objective's basin holds at 1 degree."""

from __future__ import annotations

import pytest

from repo_scripts import load_script


@pytest.mark.slow
def test_quick_diagnosis_runs_and_a_one_degree_error_is_pulled_back(capsys, single_thread):
    module = load_script("benchmarks/stand_in_diagnosis.py")
    assert module.main(["--quick"]) == 0
    lines = capsys.readouterr().out.splitlines()
    one_degree = next(line for line in lines if line.strip().startswith("truth + 1 deg"))
    before, after = (float(v) for v in one_degree.split()[4:6])
    assert before > 0.5 and after < 0.2 * before
    assert any(line.strip().startswith("snow/junctions/7 (demo)") for line in lines)
