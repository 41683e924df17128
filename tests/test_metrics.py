"""Trajectory metrics against hand-computed cases and known transforms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gpa_adapt.errors import DataError
from gpa_adapt.geometry.se3 import make_se3, so3_exp
from gpa_adapt.metrics import (
    AbsoluteTrajectoryError,
    KittiOdometryError,
    RelativePoseError,
    Similarity,
    align_trajectory,
    evaluate_files,
    evaluate_trajectories,
    format_results_table,
    kitti_segment_errors,
    relative_pose_errors,
    rpe_pairs,
    umeyama,
)
from gpa_adapt.trajectory_io import write_kitti, write_tum


def wavy_trajectory(n: int = 60, seed: int = 0) -> torch.Tensor:
    """A camera driving a curvy 3-D path with a turning heading, ``(n, 4, 4)`` float64."""
    gen = torch.Generator().manual_seed(seed)
    s = torch.linspace(0, 6, n, dtype=torch.float64)
    t = torch.stack([10 * torch.sin(s), 0.5 * torch.cos(3 * s), 8 * s], dim=-1)
    yaw = torch.stack([0.1 * torch.randn(n, generator=gen, dtype=torch.float64), s * 0.3, 0 * s], dim=-1)
    return make_se3(so3_exp(yaw), t)


def straight_line(n: int, step: float = 1.0) -> torch.Tensor:
    t = torch.zeros(n, 3, dtype=torch.float64)
    t[:, 2] = torch.arange(n, dtype=torch.float64) * step
    return make_se3(torch.eye(3, dtype=torch.float64).expand(n, 3, 3), t)


def known_similarity() -> Similarity:
    R = so3_exp(torch.tensor([0.3, -1.2, 0.7], dtype=torch.float64))
    return Similarity(torch.tensor(2.5, dtype=torch.float64), R, torch.tensor([4.0, -3.0, 12.0]).double())


def test_umeyama_recovers_known_sim3_and_zero_ate():
    gt = wavy_trajectory()
    S = known_similarity()
    est = S.apply_poses(gt)
    recovered = umeyama(gt[:, :3, 3], est[:, :3, 3], mode="sim3")
    torch.testing.assert_close(recovered.matrix(), S.matrix(), atol=1e-10, rtol=0)
    aligned, inverse = align_trajectory(est, gt, "sim3")
    torch.testing.assert_close(aligned, gt, atol=1e-10, rtol=0)
    assert inverse.s.item() == pytest.approx(1 / 2.5, rel=1e-12)
    ate = AbsoluteTrajectoryError(align="sim3")
    ate.update(est, gt)
    out = ate.compute()
    assert out["rmse"].item() < 1e-9
    # SE(3) cannot absorb the scale: error stays large
    ate_se3 = AbsoluteTrajectoryError(align="se3")
    ate_se3.update(est, gt)
    assert ate_se3.compute()["rmse"].item() > 1.0


def test_weighted_umeyama_ignores_zero_weight_outliers():
    gen = torch.Generator().manual_seed(1)
    src = torch.randn(50, 3, generator=gen, dtype=torch.float64)
    S = known_similarity()
    dst = S.apply_points(src)
    dst[:10] += 100.0
    w = torch.ones(50, dtype=torch.float64)
    w[:10] = 0
    torch.testing.assert_close(umeyama(src, dst, w).matrix(), S.matrix(), atol=1e-10, rtol=0)


def test_scale_only_and_se3_alignment():
    gt = wavy_trajectory()
    est = gt.clone()
    est[:, :3, 3] *= 3.0
    aligned, T = align_trajectory(est, gt, "scale")
    assert T.s.item() == pytest.approx(1 / 3, rel=1e-12)
    torch.testing.assert_close(aligned, gt, atol=1e-10, rtol=0)
    rigid = Similarity(torch.tensor(1.0).double(), known_similarity().R, known_similarity().t)
    aligned, T = align_trajectory(rigid.apply_poses(gt), gt, "se3")
    torch.testing.assert_close(aligned, gt, atol=1e-10, rtol=0)


def test_known_noise_gives_expected_rmse():
    gt = straight_line(400)
    # exact-length errors, no alignment: every frame 0.2 m off
    offsets = 0.2 * torch.tensor([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=torch.float64)
    est = gt.clone()
    est[:, :3, 3] += offsets.repeat(100, 1)
    est[0] = gt[0]  # keep the anchor exact so re-anchoring changes nothing
    res = evaluate_trajectories(gt, est, align="none", kitti=False)
    assert res["ate.rmse"] == pytest.approx(0.2 * math.sqrt(399 / 400), rel=1e-12)
    assert res["ate.max"] == pytest.approx(0.2)
    # Gaussian noise of sigma per axis under Sim(3): RMSE ~ sigma * sqrt(3)
    gt = wavy_trajectory(4000)
    gen = torch.Generator().manual_seed(2)
    est = known_similarity().apply_poses(gt)
    sigma = 0.05
    est[:, :3, 3] += sigma * 2.5 * torch.randn(4000, 3, generator=gen, dtype=torch.float64)
    ate = AbsoluteTrajectoryError()
    ate.update(est, gt)
    assert ate.compute()["rmse"].item() == pytest.approx(sigma * math.sqrt(3), rel=0.03)


def test_rpe_hand_built_case():
    gt = straight_line(7)
    est = gt.clone()
    est[3:, 2, 3] += 0.5  # the step 2 -> 3 is 0.5 m too long, later steps exact
    est[5, :3, :3] = so3_exp(torch.tensor([0.0, math.radians(10.0), 0.0], dtype=torch.float64))
    trans, rot = relative_pose_errors(est, gt, 1, "f")
    # pairs (i, i+1): translation errors 0.5 at pair 2; rotation 10 deg on pairs 4 and 5
    torch.testing.assert_close(trans[[0, 1, 3, 4]], torch.zeros(4, dtype=torch.float64), atol=1e-12, rtol=0)
    assert trans[2].item() == pytest.approx(0.5)
    # pair 5->6 undoes the rotation: E = R5 with translation R5^T * 1 m vs 1 m
    assert trans[5].item() == pytest.approx(2 * math.sin(math.radians(5.0)), rel=1e-9)
    torch.testing.assert_close(rot, torch.tensor([0, 0, 0, 0, 10, 10]).double(), atol=1e-6, rtol=0)
    # evo's pair choice: non-overlapping for delta > 1, all pairs on request, metres along the path
    assert rpe_pairs(gt, 2)[0].tolist() == [0, 2, 4]
    assert rpe_pairs(gt, 2, all_pairs=True)[0].tolist() == [0, 1, 2, 3, 4]
    i, j = rpe_pairs(straight_line(11, step=0.5), 2.0, "m")
    assert (i.tolist(), j.tolist()) == ([0, 4], [4, 8])
    rpe = RelativePoseError(delta=1, align="none")
    rpe.update(est, gt)
    assert rpe.compute()["trans_mean"].item() == pytest.approx((0.5 + trans[5].item()) / 6)
    with pytest.raises(DataError, match="too short for an RPE delta of 10 f"):
        relative_pose_errors(est, gt, 10)


def test_kitti_segment_metric_hand_built_case():
    gt = straight_line(250)
    est = gt.clone()
    est[:, :3, 3] *= 1.1  # 10 % too long everywhere, no rotation error
    t_err, r_err, length = kitti_segment_errors(est, gt)
    # 100 m segments end 101 frames later (first distance exceeding 100): starts 0..140 -> 15 segments,
    # 200 m segments: starts 0..40 -> 5; the error is 10 % of the travelled 101 / 201 m, divided by L.
    assert (length == 100).sum().item() == 15 and (length == 200).sum().item() == 5
    expected = (length + 1) * 0.1 / length  # 10.1 / 100 and 20.1 / 200
    torch.testing.assert_close(t_err, expected, atol=1e-12, rtol=0)
    assert r_err.abs().max().item() < 1e-7
    metric = KittiOdometryError(align="none")
    metric.update(est, gt)
    assert metric.compute()["t_rel"].item() == pytest.approx((15 * 10.1 + 5 * 10.05) / 20)


def test_short_trajectory_kitti_is_none_unless_asked():
    gt = straight_line(30)
    est = gt.clone()
    res = evaluate_trajectories(gt, est)
    assert res["kitti.t_rel"] is None and res["kitti.r_rel"] is None
    assert "too short" in res["kitti.note"]
    assert "n/a (path too short" in format_results_table(res)
    with pytest.raises(DataError, match=r"path of 29\.0 m \(30 poses\) is too short for KITTI segments"):
        evaluate_trajectories(gt, est, kitti=True)
    metric = KittiOdometryError()
    metric.update(est, gt)
    with pytest.raises(DataError, match="no sequence is long enough"):
        metric.compute()


def test_metric_states_merge_like_ddp():
    """Per-rank states concatenate (what DDP's "cat" reduction does) into the single-process result."""
    seqs = [
        (known_similarity().apply_poses(wavy_trajectory(80, s)), wavy_trajectory(80, s + 10)) for s in (0, 1)
    ]
    for make in (AbsoluteTrajectoryError, RelativePoseError, lambda: KittiOdometryError(lengths=(50.0,))):
        single, rank0, rank1 = make(), make(), make()
        for est, gt in seqs:
            single.update(est, gt)
        rank0.update(*seqs[0])
        rank1.update(*seqs[1])
        rank0.merge_state(rank1)
        for key, value in single.compute().items():
            torch.testing.assert_close(rank0.compute()[key], value)
        assert all(rank0._reductions[name].__name__ == "dim_zero_cat" for name in rank0._defaults)


def test_evaluate_files_tum_association_and_kitti_errors(tmp_path):
    gt = wavy_trajectory(50)
    est = known_similarity().apply_poses(gt)
    stamps = 100.0 + 0.1 * np.arange(50)
    write_tum(tmp_path / "gt.txt", stamps, gt)
    # estimate: every other frame, stamps 3 ms late, plus one stamp with no partner
    keep = np.arange(0, 50, 2)
    est_stamps = np.append(stamps[keep] + 0.003, 200.0)
    est_poses = torch.cat([est[keep], est[-1:]])
    write_tum(tmp_path / "est.txt", est_stamps, est_poses)
    res = evaluate_files(tmp_path / "gt.txt", tmp_path / "est.txt")
    assert res["num_poses"] == 25
    assert res["ate.rmse"] < 1e-8 and res["ate.scale"] == pytest.approx(0.4)
    with pytest.raises(DataError, match="only 0 poses"):
        evaluate_files(tmp_path / "gt.txt", tmp_path / "est.txt", max_diff=0.001)
    write_kitti(tmp_path / "gt_k.txt", gt)
    write_kitti(tmp_path / "est_k.txt", est[:-1])
    with pytest.raises(DataError, match=r"has 49 poses but .*gt_k\.txt has 50"):
        evaluate_files(tmp_path / "gt_k.txt", tmp_path / "est_k.txt")
    with pytest.raises(DataError, match="one has timestamps"):
        evaluate_files(tmp_path / "gt_k.txt", tmp_path / "est.txt")
    # a KITTI estimate with a frame-index column is matched by index
    rows = est[keep].numpy()[:, :3, :].reshape(-1, 12)
    text = "".join(f"{i} " + " ".join(map(str, r.tolist())) + "\n" for i, r in zip(keep.tolist(), rows))
    (tmp_path / "est_idx.txt").write_text(text)
    res = evaluate_files(tmp_path / "gt_k.txt", tmp_path / "est_idx.txt", align="sim3")
    assert res["num_poses"] == 25 and res["ate.rmse"] < 1e-8
