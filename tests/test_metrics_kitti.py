"""Reproduce DF-VO's published KITTI 09 metrics (README of ../shared/data/kitti-metrics-09)."""

from __future__ import annotations

from pathlib import Path

import pytest

from gpa_adapt.metrics import evaluate_files

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "kitti-metrics-09"

pytestmark = [
    pytest.mark.kitti,
    pytest.mark.skipif(not DATA.is_dir(), reason=f"KITTI metric data not found at {DATA}"),
]

# file, alignment, t_err %, r_err deg/100 m, ATE RMSE m, RPE mean m, RPE mean deg (published precision)
PUBLISHED = [
    ("dfvo-mono_09.txt", "sim3", "2.47", "0.30", "11.023", "0.0546", "0.0373"),
    ("dfvo-stereo_09.txt", "se3", "2.61", "0.29", "10.880", "0.0557", "0.0370"),
]


def rounded_like(value: float, published: str) -> str:
    decimals = len(published.split(".")[1])
    return f"{value:.{decimals}f}"


@pytest.mark.parametrize(("name", "align", "t_rel", "r_rel", "ate", "rpe_t", "rpe_r"), PUBLISHED)
def test_dfvo_published_numbers(name, align, t_rel, r_rel, ate, rpe_t, rpe_r):
    res = evaluate_files(DATA / "gt_09.txt", DATA / name, align=align, kitti=True)
    assert res["num_poses"] == 1591
    got = {
        "t_rel": rounded_like(res["kitti.t_rel"], t_rel),
        "r_rel": rounded_like(res["kitti.r_rel"], r_rel),
        "ate": rounded_like(res["ate.rmse"], ate),
        "rpe_t": rounded_like(res["rpe_trans.mean"], rpe_t),
        "rpe_r": rounded_like(res["rpe_rot.mean"], rpe_r),
    }
    assert got == {"t_rel": t_rel, "r_rel": r_rel, "ate": ate, "rpe_t": rpe_t, "rpe_r": rpe_r}
