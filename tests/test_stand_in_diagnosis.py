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


@pytest.mark.parametrize("loss_scale", [1, 2])
def test_the_scale_scan_finds_the_true_scale_with_exact_depth_and_poses(loss_scale, single_thread):
    """With ground-truth poses and depth the loss's preferred translation scale is the true one."""
    import torch
    import torch.nn.functional as F

    module = load_script("benchmarks/stand_in_diagnosis.py")
    target = ("clear", "junctions", 9001)
    size = (module.SIZE[0] * loss_scale, module.SIZE[1] * loss_scale)
    seq = module.render_sequence("clear", 60, size=size, seed=9001, route="junctions", stops=0)

    def oracle(images, K, idx):
        truth = module.se3_inverse(seq.poses[idx[:1]]) @ seq.poses[idx]
        depth = F.interpolate(seq.depth[idx][:, None].float(), size=module.SIZE, mode="nearest")[:, 0]
        depth = torch.where(depth > 0, depth, torch.full_like(depth, 80.0))
        return truth.float(), depth[None], torch.ones_like(depth)[None]

    rows = module.scale_scan(oracle, target, loss_scale, stride=18)
    assert len(rows["argmin"]) == 4  # windows at frames 0, 18, 36, 54
    assert all(abs(need) < 1e-6 for need in rows["need"])
    step = float(module.SCAN_LOGS[1] - module.SCAN_LOGS[0])
    assert all(abs(best) <= step + 1e-6 for best in rows["argmin"]), rows["argmin"]
