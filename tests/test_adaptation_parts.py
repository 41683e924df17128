"""``benchmarks/adaptation_parts.py``: with the poses fixed to the truth, depth must learn."""

from __future__ import annotations

import json

import pytest

from repo_scripts import load_script


@pytest.mark.slow
def test_part_a_lowers_depth_error_on_the_demo_target(tmp_path, single_thread):
    module = load_script("benchmarks/adaptation_parts.py")
    out = tmp_path / "parts.json"
    argv = ["--parts", "a", "--targets", "demo (snow/junctions/7)", "--steps", "150", "--json", str(out)]
    assert module.main(argv) == 0
    (row,) = json.loads(out.read_text())
    assert row["part"] == "a" and row["steps"] == 150
    assert row["after"]["abs_rel"] < 0.8 * row["before"]["abs_rel"]
    # part (a) trains depth against ground-truth poses; the ratios stay finite and are reported
    assert row["after"]["centre_ratio"] > 0 and row["after"]["rot_ratio"] > 0
