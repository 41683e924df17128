"""Depth metrics: hand-computed cases, and an independent numpy Monodepth2 protocol on dense and sparse GT."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from gpa_adapt.data import plan_geometry, resize_depth_nearest
from gpa_adapt.errors import DataError
from gpa_adapt.metrics import DEPTH_METRICS, DepthErrors, depth_crop_mask, depth_errors

MIN_DEPTH, MAX_DEPTH = 1e-3, 80.0


def numpy_protocol(pred, gt, *, min_depth=MIN_DEPTH, max_depth=MAX_DEPTH, scaling="median", crop=None):
    """Monodepth2's evaluation loop, written out image by image with numpy boolean indexing."""
    pred = np.asarray(pred, np.float64).reshape(-1, *np.shape(pred)[-2:])
    gt = np.asarray(gt, np.float64).reshape(pred.shape)
    h, w = gt.shape[-2:]
    mask = (gt > min_depth) & (gt < max_depth)
    if crop is not None:
        fractions = {"garg": [0.40810811, 0.99189189, 0.03594771, 0.96405229],
                     "eigen": [0.3324324, 0.91351351, 0.0359477, 0.96405229]}[crop]  # fmt: skip
        box = (np.array(fractions) * np.array([h, h, w, w])).astype(np.int32)
        crop_mask = np.zeros((h, w), bool)
        crop_mask[box[0] : box[1], box[2] : box[3]] = True
        mask &= crop_mask
    if scaling == "sequence":
        sequence_ratio = np.median(gt[mask]) / np.median(pred[mask])
    rows = []
    for p, g, m in zip(pred, gt, mask):
        p, g = p[m], g[m]
        if g.size == 0:
            continue
        if scaling == "median":
            p = p * (np.median(g) / np.median(p))
        elif scaling == "sequence":
            p = p * sequence_ratio
        p = np.clip(p, min_depth, max_depth)
        thresh = np.maximum(g / p, p / g)
        rows.append([
            np.mean(np.abs(g - p) / g),
            np.mean((g - p) ** 2 / g),
            np.sqrt(np.mean((g - p) ** 2)),
            np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2)),
            (thresh < 1.25).mean(),
            (thresh < 1.25**2).mean(),
            (thresh < 1.25**3).mean(),
        ])  # fmt: skip
    return dict(zip(DEPTH_METRICS, np.mean(rows, 0)))


def street_depth(n: int, h: int, w: int, seed: int) -> np.ndarray:
    """Dense metric depth ``(n, h, w)`` of a road plane 1.65 m below the camera and boxes; 0 on sky."""
    rng = np.random.default_rng(seed)
    fy, cy = 0.9 * w, 0.4 * h
    v = np.arange(h)[:, None] + 0.0 * np.arange(w)[None, :]
    road = np.where(v > cy + 0.5, 1.65 * fy / np.maximum(v - cy, 1e-6), 0.0)
    out = np.empty((n, h, w))
    for i in range(n):
        depth = road.copy()
        for _ in range(4):
            y0, x0 = rng.integers(0, h // 2), rng.integers(0, w - 8)
            depth[y0 : y0 + h // 3, x0 : x0 + w // 6] = rng.uniform(3.0, 60.0)
        out[i] = np.where(depth > 120.0, 0.0, depth)
    return out


def noisy_prediction(gt: np.ndarray, seed: int, scale: float = 0.37) -> np.ndarray:
    """A prediction in another scale, with multiplicative noise, defined on every pixel (sky included)."""
    rng = np.random.default_rng(seed + 100)
    filled = np.where(gt > 0, gt, 90.0)
    return scale * filled * np.exp(rng.normal(0.0, 0.25, gt.shape))


def lidar_png(depth: np.ndarray, path, seed: int) -> np.ndarray:
    """~64 scan lines of depth as a KITTI annotated-depth PNG (uint16, metres x 256, 0 = none), read back."""
    rng = np.random.default_rng(seed + 200)
    h, w = depth.shape
    keep = np.zeros_like(depth, bool)
    rows = np.unique(np.linspace(0.35 * h, h - 1, 64).astype(int))
    keep[rows] = rng.random((rows.size, w)) < 0.6
    stored = np.where(keep & (depth > 0), np.round(depth * 256.0), 0).astype(np.uint16)
    cv2.imwrite(str(path), stored)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    return raw.astype(np.float64) / 256.0


def assert_matches(got: dict, want: dict) -> None:
    assert set(got) == set(DEPTH_METRICS)
    for key in DEPTH_METRICS:
        assert got[key].item() == pytest.approx(want[key], rel=1e-4, abs=1e-12), key


def test_hand_computed_metric_depth():
    # valid ground truth 1, 2, 4, 8 (0 = no measurement, 90 beyond max_depth); thresholds 1.2, 1.5, 1.8, 2.5
    gt = torch.tensor([[1.0, 2.0, 0.0], [4.0, 8.0, 90.0]])
    pred = torch.tensor([[1.2, 3.0, 5.0], [4.0 / 1.8, 20.0, 1.0]])
    got = depth_errors(pred, gt, scaling="none")
    p = np.array([1.2, 3.0, 4.0 / 1.8, 20.0])
    g = np.array([1.0, 2.0, 4.0, 8.0])
    assert got["abs_rel"].item() == pytest.approx((0.2 + 0.5 + (4 - 4 / 1.8) / 4 + 1.5) / 4)
    assert got["sq_rel"].item() == pytest.approx((0.04 + 0.5 + (4 - 4 / 1.8) ** 2 / 4 + 18.0) / 4)
    assert got["rmse"].item() == pytest.approx(math.sqrt((0.04 + 1.0 + (4 - 4 / 1.8) ** 2 + 144.0) / 4))
    assert got["rmse_log"].item() == pytest.approx(math.sqrt(np.mean(np.log(g / p) ** 2)))
    assert [got[k].item() for k in ("a1", "a2", "a3")] == pytest.approx([0.25, 0.5, 0.75])


def test_hand_computed_median_scaling_averages_the_middle_two_and_clamps():
    gt = torch.tensor([[1.0, 2.0], [4.0, 10.0]])
    pred = torch.ones(2, 2)
    # median(gt) = 3 (not the lower middle 2), median(pred) = 1: every prediction becomes 3
    got = depth_errors(pred, gt)
    assert got["abs_rel"].item() == pytest.approx((2.0 + 0.5 + 0.25 + 0.7) / 4)
    exact = depth_errors(gt * 0.25, gt)
    assert exact["abs_rel"].item() == pytest.approx(0.0, abs=1e-12)
    assert exact["a1"].item() == 1.0
    # scaled prediction 200 m is clamped to max_depth = 80 before the errors
    clamped = depth_errors(torch.tensor([[200.0, 40.0]]), torch.tensor([[40.0, 40.0]]), scaling="none")
    assert clamped["abs_rel"].item() == pytest.approx((1.0 + 0.0) / 2)
    low = depth_errors(torch.tensor([[0.0, 5.0]]), torch.tensor([[5.0, 5.0]]), scaling="none", min_depth=0.5)
    assert low["abs_rel"].item() == pytest.approx((0.9 + 0.0) / 2)


def test_images_are_averaged_with_equal_weight_and_empty_images_skipped():
    gt = torch.zeros(3, 2, 2)
    gt[0] = 2.0
    gt[1, 0, 0] = 4.0  # one valid pixel
    pred = torch.full((3, 2, 2), 2.0)
    per_image = depth_errors(pred, gt, scaling="none", reduction="none")
    assert per_image["abs_rel"].shape == (3,)
    assert per_image["abs_rel"][:2].tolist() == pytest.approx([0.0, 0.5])
    assert math.isnan(per_image["abs_rel"][2].item())
    assert depth_errors(pred, gt, scaling="none")["abs_rel"].item() == pytest.approx(0.25)
    assert math.isnan(depth_errors(pred, torch.zeros(3, 2, 2))["rmse"].item())


def test_garg_and_eigen_crops_on_kitti_size():
    mask = depth_crop_mask(375, 1242, "garg")
    rows, cols = mask.any(1).nonzero()[:, 0], mask.any(0).nonzero()[:, 0]
    # int(0.40810811 * 375) = 153 .. int(0.99189189 * 375) = 371, int(0.03594771 * 1242) = 44 .. 1197
    assert (rows.min().item(), rows.max().item() + 1, cols.min().item(), cols.max().item() + 1) == (
        153,
        371,
        44,
        1197,
    )
    assert mask.sum().item() == (371 - 153) * (1197 - 44)
    eigen = depth_crop_mask(375, 1242, "eigen")
    assert eigen.any(1).nonzero()[0, 0].item() == 124  # int(0.3324324 * 375)
    assert depth_crop_mask(4, 5, None).all()


@pytest.mark.parametrize("scaling", ["median", "sequence", "none"])
@pytest.mark.parametrize("crop", [None, "garg"])
def test_matches_numpy_protocol_on_dense_ground_truth(scaling, crop):
    gt = street_depth(4, 96, 320, seed=1)
    pred = noisy_prediction(gt, seed=1, scale=1.0 if scaling == "none" else 0.37)
    pred_t, gt_t = torch.from_numpy(pred).float(), torch.from_numpy(gt).float()
    got = depth_errors(pred_t, gt_t, scaling=scaling, crop=crop)
    want = numpy_protocol(pred.astype(np.float32), gt.astype(np.float32), scaling=scaling, crop=crop)
    assert_matches(got, want)


@pytest.mark.parametrize("scaling", ["median", "sequence"])
def test_matches_numpy_protocol_on_sparse_kitti_png_ground_truth(tmp_path, scaling):
    dense = street_depth(3, 375, 1242, seed=2)
    gt = np.stack([lidar_png(d, tmp_path / f"{i:010d}.png", i) for i, d in enumerate(dense)])
    assert 0.02 < (gt > 0).mean() < 0.2  # LiDAR-like density
    pred = noisy_prediction(gt, seed=2)
    got = depth_errors(torch.from_numpy(pred), torch.from_numpy(gt), scaling=scaling, crop="garg")
    assert_matches(got, numpy_protocol(pred, gt, scaling=scaling, crop="garg"))
    # at the network's resolution: nearest-neighbour ground truth keeps only measured values
    small_gt = resize_depth_nearest(torch.from_numpy(gt), (154, 518))
    assert set(np.unique(small_gt.numpy())) <= set(np.unique(gt))
    small_pred = torch.from_numpy(noisy_prediction(small_gt.numpy(), seed=3))
    assert_matches(depth_errors(small_pred, small_gt), numpy_protocol(small_pred.numpy(), small_gt.numpy()))


def test_batched_shapes_and_the_metric_class_equal_one_call():
    gt = torch.from_numpy(street_depth(6, 40, 120, seed=4)).reshape(2, 3, 40, 120)
    pred = torch.from_numpy(noisy_prediction(gt.numpy(), seed=4))
    whole = depth_errors(pred, gt)
    assert depth_errors(pred, gt, reduction="none")["rmse"].shape == (2, 3)
    metric = DepthErrors()
    metric.update(pred[0], gt[0])
    metric.update(pred[1, :1], gt[1, :1])
    metric.update(pred[1, 1:], gt[1, 1:])
    metric.update(pred[0], torch.zeros_like(gt[0]))  # images without ground truth add nothing
    result = metric.compute()
    assert result["images"].item() == 6
    for key in DEPTH_METRICS:
        assert result[key].item() == pytest.approx(whole[key].item(), rel=1e-12), key


def test_bad_inputs_are_named():
    with pytest.raises(DataError, match=r"same shape.*\(2, 3\) and \(2, 4\)"):
        depth_errors(torch.ones(2, 3), torch.ones(2, 4))
    with pytest.raises(DataError, match="scaling"):
        depth_errors(torch.ones(2, 3), torch.ones(2, 3), scaling="mean")
    with pytest.raises(DataError, match="crop"):
        depth_errors(torch.ones(2, 3), torch.ones(2, 3), crop="kitti")
    with pytest.raises(DataError, match="NaN or infinite"):
        depth_errors(torch.tensor([[math.nan, 1.0]]), torch.ones(1, 2))
    with pytest.raises(DataError, match="scaling"):
        DepthErrors(scaling="per-frame")


def test_window_geometry_carries_depth_by_nearest_neighbour():
    depth = torch.arange(1.0, 1.0 + 37 * 122).reshape(37, 122)
    crop = plan_geometry((37, 122), (14, 28), "crop")
    out = crop.apply_depth(depth)
    assert out.shape == (14, 28)
    top, left = crop.offset
    scaled = resize_depth_nearest(depth, crop.scaled_hw)
    assert torch.equal(out, scaled[top : top + 14, left : left + 28])
    pad = plan_geometry((37, 122), (28, 28), "pad").apply_depth(depth)
    assert (
        pad.shape == (28, 28)
        and (pad == 0).any()
        and set(pad[pad > 0].tolist()) <= set(depth.flatten().tolist())
    )
    # the pixel-centre rule: output row v reads source row floor((v + 0.5) * 37 / 14)
    rows = resize_depth_nearest(depth, (14, 122))[:, 0]
    assert rows.tolist() == [depth[int((v + 0.5) * 37 / 14), 0].item() for v in range(14)]
