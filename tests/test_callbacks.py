"""TrajectoryEvalCallback in a real (tiny) Lightning run, and the OpenCV plotting helpers."""

from __future__ import annotations

import cv2
import lightning.pytorch as pl
import numpy as np
import pytest
import torch

from gpa_adapt.callbacks import TrajectoryEvalCallback, plot_trajectories_topdown, save_depth_strip
from gpa_adapt.errors import DataError
from gpa_adapt.inference import WindowPrediction
from test_inference_chaining import H, Oracle, ToySequence, W, gt_trajectory


class TinyModule(pl.LightningModule):
    """One parameter to train; ``predict_window`` answers with the GT oracle."""

    def __init__(self, gt: torch.Tensor) -> None:
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(1))
        self.oracle = Oracle(gt)
        self.modes: list[bool] = []

    def predict_window(self, images: torch.Tensor) -> WindowPrediction:
        self.modes.append(self.training)
        return self.oracle(images)

    def training_step(self, batch, batch_idx):
        return ((self.weight - batch[0]) ** 2).mean()

    def validation_step(self, batch, batch_idx):
        return None

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)

    def train_dataloader(self):
        return torch.utils.data.DataLoader(torch.utils.data.TensorDataset(torch.ones(8, 1)), batch_size=2)

    def val_dataloader(self):
        return torch.utils.data.DataLoader(torch.utils.data.TensorDataset(torch.ones(2, 1)), batch_size=2)


def test_callback_logs_metrics_and_saves_plots(tmp_path):
    seq = ToySequence(16)
    module = TinyModule(seq.gt_poses)
    callback = TrajectoryEvalCallback({"toy": seq}, every_n_steps=2, window=6, overlap=2, resize=(H, W))
    trainer = pl.Trainer(
        default_root_dir=tmp_path, max_steps=4, logger=False, enable_checkpointing=False,
        enable_progress_bar=False, enable_model_summary=False, callbacks=[callback],
        num_sanity_val_steps=1, accelerator="cpu",
    )  # fmt: skip
    trainer.fit(module)
    assert module.modes and not any(module.modes)  # predicted in eval mode ...
    assert module.training  # ... and training mode restored
    assert trainer.callback_metrics["traj/toy/ate_rmse"].item() < 1e-4
    assert "traj/toy/rpe_rot_rmse" in trainer.callback_metrics
    names = sorted(p.name for p in (tmp_path / "trajectory_eval").iterdir())
    # steps 2 and 4 from training, step 4 again at validation end (same files); no sanity-check run
    assert names == [
        "toy_step0000002_depth.png", "toy_step0000002_traj.png",
        "toy_step0000004_depth.png", "toy_step0000004_traj.png",
    ]  # fmt: skip
    strip = cv2.imread(str(tmp_path / "trajectory_eval" / "toy_step0000004_depth.png"))
    assert strip.shape == (2 * H, 6 * W, 3)
    assert callback.last_results["toy"]["num_poses"] == 16


def test_topdown_plot_draws_both_curves(tmp_path):
    gt = gt_trajectory(30)
    est = gt.clone()
    est[:, :3, 3] += 0.5
    path = plot_trajectories_topdown(
        gt, est, tmp_path / "plot.png", window_ids=np.repeat([0, 1, 2], 10), size=300
    )
    img = cv2.imread(str(path))
    assert img.shape == (300, 300, 3)
    green = (img[..., 1] > 150) & (img[..., 0] < 100) & (img[..., 2] < 100)
    red = (img[..., 2] > 180) & (img[..., 1] < 80) & (img[..., 0] < 80)
    assert green.sum() > 100 and red.sum() > 30
    # the chained estimate is one red line from its first to its last pose, window starts crossed on it
    plot = np.s_[90:255]  # below the legend, above the scale bar
    black = (img[plot] < 60).all(axis=2)
    line = cv2.dilate((red[plot] | black).astype(np.uint8), np.ones((3, 3), np.uint8))
    assert cv2.connectedComponents(line)[0] - 1 == 1 and black.sum() > 60
    rows = np.nonzero(red[40:].any(axis=1))[0]
    assert rows.max() - rows.min() > 180  # red all the way, not only the first window
    plot_trajectories_topdown(None, est[:, :3, 3], tmp_path / "est_only.png")
    with pytest.raises(DataError, match="est must be poses"):
        plot_trajectories_topdown(gt, torch.zeros(5, 2), tmp_path / "bad.png")


def test_depth_strip_colours_and_invalid_pixels(tmp_path):
    depths = torch.linspace(1, 10, 10)[:, None, None].expand(10, 8, 12).clone()
    depths[:, 0, 0] = 0  # invalid
    path = save_depth_strip(depths, tmp_path / "strip.png", max_frames=4)
    img = cv2.imread(str(path))
    assert img.shape == (8, 4 * 12, 3)
    assert (img[0, 0] == 0).all()
    # nearer (smaller depth) frames are brighter in the magma map
    assert img[4, 2].sum() > img[4, 3 * 12 + 2].sum()
    with pytest.raises(DataError, match="at least one depth map"):
        save_depth_strip([], tmp_path / "none.png")
