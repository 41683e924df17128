"""``benchmarks/objective_oracle.py``: the objective prefers the true poses; the descent reports errors."""

from __future__ import annotations

import math

import pytest

from repo_scripts import load_script


@pytest.fixture(scope="module")
def oracle():
    return load_script("benchmarks/objective_oracle.py")


def test_the_truth_is_cheaper_than_the_networks_poses_with_exact_depth(oracle, single_thread):
    from gpa_adapt.adapt import GPAModule

    module = GPAModule.from_backbone("demo", "bench")
    module.eval()
    target = oracle.render("urban", "curves", 41)
    row = oracle.preference(module, target)
    assert row["windows"] == 19
    # the packaged stand-in's poses are far from the truth (per-window centres ~10x constant
    # velocity's): with the exact depth the loss must say so in (nearly) every window
    assert row["gt_depth"] >= 17
    assert row["gt_depth/gt"] < 0.7 * row["gt_depth/net"]


def test_descent_starts_from_the_networks_poses(oracle, single_thread):
    from gpa_adapt.adapt import GPAModule

    module = GPAModule.from_backbone("demo", "bench")
    module.eval()
    target = oracle.render("urban", "curves", 41)
    (t0, r0), (t1, r1) = oracle.descend(module, target, 9, stages=[0.0], steps=0, lr=1e-3)
    assert (t0, r0) == (t1, r1)  # no steps: the network's own poses
    (s0, q0), (s1, q1) = oracle.descend(module, target, 9, stages=[2.0, 0.0], steps=5, lr=1e-3)
    assert (s0, q0) == (t0, r0)
    assert all(math.isfinite(v) for v in (s1, q1)) and (s1, q1) != (s0, q0)
