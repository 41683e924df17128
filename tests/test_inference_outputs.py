"""run_prediction output folder, model adapters (predict_window, raw VGGT-like module), writers."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch import nn

from gpa_adapt.backbone.pose_encoding import extri_intri_to_pose_encoding
from gpa_adapt.errors import DataError
from gpa_adapt.geometry.se3 import se3_inverse
from gpa_adapt.inference import (
    PlyWriter,
    WindowPrediction,
    predict_trajectory,
    read_depth_png,
    run_prediction,
)
from gpa_adapt.metrics import evaluate_files, evaluate_trajectories
from gpa_adapt.trajectory_io import load_trajectory
from test_inference_chaining import H, Oracle, ToySequence, W, gt_depth, oracle_window


def test_run_prediction_writes_all_outputs(tmp_path):
    seq = ToySequence(20)
    out = run_prediction(
        Oracle(seq.gt_poses), seq, tmp_path / "run", window=6, overlap=2, resize=(H, W),
        save_depth="png", save_conf=True, save_ply=True, progress=False, ply_stride=2,
    )  # fmt: skip
    kitti = load_trajectory(out / "poses.txt")
    tum = load_trajectory(out / "poses_tum.txt")
    assert kitti.fmt == "kitti" and tum.fmt == "tum" and len(kitti) == len(tum) == 20
    np.testing.assert_allclose(tum.timestamps, seq.timestamps.numpy(), atol=1e-9)
    np.testing.assert_allclose(tum.poses, kitti.poses, atol=1e-9)
    assert evaluate_trajectories(seq.gt_poses, kitti.poses, kitti=False)["ate.rmse"] < 1e-4
    # the TUM file evaluates against a TUM GT with association
    from gpa_adapt.trajectory_io import write_tum

    write_tum(tmp_path / "gt_tum.txt", seq.timestamps, seq.gt_poses)
    assert evaluate_files(tmp_path / "gt_tum.txt", out / "poses_tum.txt")["ate.rmse"] < 1e-4
    depths = sorted((out / "depth").iterdir())
    assert [p.name for p in depths[:2]] == ["000000.png", "000001.png"] and len(depths) == 20
    # depth is in the chained scale (the first window's): its ratio to GT is one constant for every frame
    meta = json.loads((out / "prediction.json").read_text())
    ratio = [np.median(read_depth_png(p) / gt_depth(i).numpy()) for i, p in enumerate(depths)]
    np.testing.assert_allclose(
        ratio, meta["window_scales"][0] * ratio[0] / meta["window_scales"][0], rtol=2e-3
    )
    assert len(list((out / "conf").glob("*.npy"))) == 20
    xyz, rgb = PlyWriter.read(out / "points.ply")
    assert xyz.shape[0] > 0 and xyz.shape == rgb.shape and np.isfinite(xyz).all()
    assert (out / "points.ply").read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")


def test_run_prediction_refuses_non_empty_folder(tmp_path):
    seq = ToySequence(12)
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    kwargs = dict(window=6, overlap=2, resize=(H, W), progress=False, save_depth="npy")
    with pytest.raises(DataError, match=r"output folder .*run is not empty.*overwrite=True"):
        run_prediction(Oracle(seq.gt_poses), seq, out, **kwargs)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    run_prediction(Oracle(seq.gt_poses), seq, out, overwrite=True, **kwargs)
    assert (out / "notes.txt").read_text() == "keep me"
    assert np.load(out / "depth" / "000003.npy").shape == (H, W)


def test_ply_points_lie_on_the_backprojected_depth(tmp_path):
    from gpa_adapt.inference.types import ChainedFrame

    K = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]])
    depth = torch.full((12, 16), 4.0)
    pose = torch.eye(4, dtype=torch.float64)
    pose[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    writer = PlyWriter(tmp_path / "p.ply", pixel_stride=2, conf_quantile=0.0)
    writer.add(ChainedFrame(0, pose, depth, None, K, 0, 1.0), torch.zeros(3, 12, 16))
    writer.close()
    xyz, rgb = PlyWriter.read(tmp_path / "p.ply")
    assert xyz.shape == (48, 3) and (rgb == 0).all()
    np.testing.assert_allclose(xyz[:, 2], 7.0, atol=1e-6)
    # pixel (u, v) = (2, 0) of the full map is the second subsampled point: x = (2 - 7.5) / 20 * 4 + 1
    np.testing.assert_allclose(xyz[1, :2], [(2 - 7.5) / 20 * 4 + 1, (0 - 5.5) / 20 * 4 + 2], atol=1e-6)


class FakeVGGT(nn.Module):
    """Returns VGGT-style outputs (world-to-camera pose encoding, depth (B, S, H, W, 1)) from GT."""

    def __init__(self, gt: torch.Tensor, K: torch.Tensor) -> None:
        super().__init__()
        self.gt, self.K = gt, K
        self.scale = nn.Parameter(torch.tensor(2.0))

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        assert not self.training and images.ndim == 5
        ids = (images[0, :, 0, 0, 0] * 1000).round().long().tolist()
        pred = oracle_window(ids, self.gt, float(self.scale))
        w2c = se3_inverse(pred.poses.double())[:, :3, :].float()
        enc = extri_intri_to_pose_encoding(
            w2c[None], self.K.expand(1, len(ids), 3, 3), tuple(images.shape[-2:])
        )
        return {"pose_enc": enc, "depth": pred.depth[None, ..., None], "depth_conf": pred.conf[None]}


def test_raw_vggt_module_is_converted_and_mode_restored():
    seq = ToySequence(14)
    # VGGT's encoding assumes a centred principal point: (W/2, H/2)
    K = torch.tensor([[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]])
    model = FakeVGGT(seq.gt_poses, K).train()
    result = predict_trajectory(
        model, seq, window=6, overlap=2, resize=(H, W), progress=False, keep_depth=True
    )
    assert model.training
    assert evaluate_trajectories(result.gt_poses, result.poses, kitti=False)["ate.rmse"] < 1e-4
    assert len(result.depths) == 14


class WithPredictWindow:
    """The GPAModule interface: ``predict_window(images, intrinsics=None)``."""

    def __init__(self, oracle: Oracle) -> None:
        self.oracle = oracle
        self.seen_K: list[torch.Tensor | None] = []

    def predict_window(
        self, images: torch.Tensor, intrinsics: torch.Tensor | None = None
    ) -> WindowPrediction:
        self.seen_K.append(intrinsics)
        return self.oracle(images)


def test_predict_window_object_and_bad_model():
    seq = ToySequence(12)
    model = WithPredictWindow(Oracle(seq.gt_poses))
    result = predict_trajectory(model, seq, 6, 2, resize=(H, W), progress=False)
    assert evaluate_trajectories(result.gt_poses, result.poses, kitti=False)["ate.rmse"] < 1e-4
    torch.testing.assert_close(model.seen_K[0], seq.K)  # the known (here unresized) K is passed on
    predict_trajectory(model, seq, 6, 2, resize=(H, W), progress=False, known_intrinsics=False)
    assert model.seen_K[-1] is None
    with pytest.raises(DataError, match="expected an object with predict_window"):
        predict_trajectory(object(), seq, 6, 2, resize=(H, W), progress=False)
    with pytest.raises(DataError, match="returned dict; expected a WindowPrediction"):
        predict_trajectory(lambda images: {}, seq, 6, 2, resize=(H, W), progress=False)
