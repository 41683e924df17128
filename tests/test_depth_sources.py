"""Ground-truth depth of sequences (KITTI annotated PNGs, rendered streets) and depth in every report."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from gpa_adapt.adapt import GPAModule, evaluate_model
from gpa_adapt.adapt.evaluate import predict_sequence
from gpa_adapt.cli import main
from gpa_adapt.data import depth_reader, open_sequence
from gpa_adapt.data.sequence import truncate
from gpa_adapt.errors import DataError
from gpa_adapt.metrics import DEPTH_METRICS, evaluate_depth_files
from gpa_adapt.recipe import EvalSection
from gpa_adapt.synth import render_sequence, write_kitti
from test_data_support import SIZE, write_folder
from test_metrics_depth import numpy_protocol


def kitti_png(path, depth: np.ndarray) -> np.ndarray:
    """Write metres as a KITTI annotated depth PNG (x 256, uint16); returns what reading gives back."""
    path.parent.mkdir(parents=True, exist_ok=True)
    stored = np.round(depth * 256.0).astype(np.uint16)
    assert cv2.imwrite(str(path), stored)
    return stored.astype(np.float32) / 256.0


def raw_drive(tmp_path, count: int = 6):
    """A KITTI raw drive ``drive/image_02/data`` with annotated depth for frames 1..count-2 only."""
    frames_dir = tmp_path / "2011_09_26_drive_0001_sync" / "image_02" / "data"
    frames_dir.mkdir(parents=True)
    write_folder(frames_dir, count=count, names="{:010d}.png")
    rng = np.random.default_rng(0)
    truth = {}
    for i in range(1, count - 1):
        depth = np.where(rng.random(SIZE) < 0.3, rng.uniform(1.0, 70.0, SIZE), 0.0)
        gt_dir = frames_dir.parents[1] / "proj_depth" / "groundtruth" / "image_02"
        truth[i] = kitti_png(gt_dir / f"{i:010d}.png", depth)
    return frames_dir, truth


def test_kitti_annotated_depth_is_found_beside_a_raw_drive(tmp_path):
    frames_dir, truth = raw_drive(tmp_path)
    seq = open_sequence(frames_dir)
    read = depth_reader(seq)
    assert read is not None and read(0) is None and read(5) is None  # KITTI leaves the ends out
    for i, depth in truth.items():
        got = read(i)
        assert got.shape == SIZE and got.dtype == torch.float32
        np.testing.assert_array_equal(got.numpy(), depth)
    assert depth_reader(truncate(seq, 3))(2) is not None
    plain = tmp_path / "plain"
    plain.mkdir()
    write_folder(plain, count=3)
    assert depth_reader(open_sequence(plain)) is None  # no depth, no reader


def test_depth_option_names_a_folder_or_a_drive(tmp_path):
    frames_dir, truth = raw_drive(tmp_path)
    annotated = tmp_path / "annotated" / "train" / "2011_09_26_drive_0001_sync"
    annotated.mkdir(parents=True)
    (frames_dir.parents[1] / "proj_depth").rename(annotated / "proj_depth")
    assert depth_reader(open_sequence(frames_dir)) is None  # nothing beside the frames any more
    by_drive = open_sequence(frames_dir, depth=annotated)
    np.testing.assert_array_equal(depth_reader(by_drive)(2).numpy(), truth[2])
    folder = annotated / "proj_depth" / "groundtruth" / "image_02"
    by_folder = open_sequence(f"folder:{frames_dir}?depth={folder}")
    np.testing.assert_array_equal(depth_reader(by_folder)(3).numpy(), truth[3])


def test_bad_depth_maps_are_named(tmp_path):
    frames_dir, _ = raw_drive(tmp_path)
    gt_dir = frames_dir.parents[1] / "proj_depth" / "groundtruth" / "image_02"
    cv2.imwrite(str(gt_dir / "0000000001.png"), np.zeros((*SIZE, 3), np.uint8))  # an 8-bit colour image
    cv2.imwrite(str(gt_dir / "0000000002.png"), np.zeros((5, 7), np.uint16))  # another size
    read = depth_reader(open_sequence(frames_dir))
    with pytest.raises(DataError, match=r"0000000001\.png is uint8 with 3 channel.*16-bit"):
        read(1)
    with pytest.raises(DataError, match=r"0000000002\.png is 7x5 but its frame is 32x24"):
        read(2)
    empty = tmp_path / "elsewhere"
    empty.mkdir()
    cv2.imwrite(str(empty / "000123.png"), np.zeros(SIZE, np.uint16))
    with pytest.raises(DataError, match=r"no map named like the frames \(e\.g\. 0000000000\.png"):
        open_sequence(frames_dir, depth=empty)
    with pytest.raises(DataError, match="is not a folder"):
        open_sequence(frames_dir, depth=tmp_path / "missing")


def test_synthetic_streets_carry_exact_depth_through_the_kitti_writer(tmp_path):
    rendered = render_sequence("clear", 3, size=(16, 40), seed=2)
    assert torch.equal(depth_reader(rendered)(1), rendered.depth[1])
    reread = depth_reader(open_sequence(write_kitti(rendered, tmp_path)))
    for i in range(3):
        error = (reread(i) - rendered.depth[i]).abs()
        assert error.max() <= 0.5 / 256 + 1e-4  # KITTI's 1/256 m quantisation
        assert torch.equal(reread(i) == 0, rendered.depth[i] == 0)  # sky stays "no measurement"


@pytest.fixture(scope="module")
def sparse_kitti(tmp_path_factory):
    """A rendered street at 56x112 in the KITTI layout, with LiDAR-like sparse annotated depth."""
    root = tmp_path_factory.mktemp("sparse")
    rendered = render_sequence("clear", 8, size=(56, 112), seed=4)
    folder = write_kitti(rendered, root)
    rng = np.random.default_rng(1)
    truth = {}
    for i in range(8):
        depth = rendered.depth[i].numpy().astype(np.float64)
        keep = (rng.random(depth.shape) < 0.25) & (np.arange(56)[:, None] > 16)
        truth[i] = kitti_png(
            folder / "proj_depth/groundtruth/image_2" / f"{i:06d}.png", np.where(keep, depth, 0)
        )
    return folder, truth


def nearest_numpy(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    rows = np.floor((np.arange(size[0]) + 0.5) * depth.shape[0] / size[0]).astype(int)
    cols = np.floor((np.arange(size[1]) + 0.5) * depth.shape[1] / size[1]).astype(int)
    return depth[rows][:, cols]


def test_evaluate_model_scores_depth_against_sparse_ground_truth_at_the_network_resolution(sparse_kitti):
    folder, truth = sparse_kitti
    module = GPAModule.from_backbone("preset:tiny", "tiny")
    section = EvalSection(window=3, overlap=1, resize=[28, 56], baselines=[], plot=False)
    summary = evaluate_model(module, [f"kitti:{folder}"], section)
    preds = {}
    predict_sequence(
        module,
        open_sequence(f"kitti:{folder}"),
        section,
        on_frame=lambda f, _: preds.setdefault(f.frame_id, f.depth),
    )
    ids = sorted(preds)
    pred = np.stack([preds[i].numpy() for i in ids])
    gt = np.stack([nearest_numpy(truth[i], (28, 56)) for i in ids])
    want = numpy_protocol(pred, gt)
    depth = summary["depth"]
    assert depth["frames"] == 8 and depth["scaling"] == "median"
    for key in DEPTH_METRICS:
        assert depth[key] == pytest.approx(want[key], rel=1e-4), key
    assert summary["sequences"]["kitti-00-image_2"]["depth"] == depth  # one sequence: pooled = its own


def test_eval_scores_predicted_depth_maps_like_the_report(sparse_kitti, tmp_path, capsys):
    folder, truth = sparse_kitti
    out = tmp_path / "pred"
    args = [
        "predict",
        "--recipe",
        "tiny",
        "--sequence",
        f"kitti:{folder}",
        "--out",
        str(out),
        "eval.resize=[28,56]",
    ]
    assert main(args) == 0
    capsys.readouterr()
    assert main(["eval", "--depth", str(out / "depth"), "--sequence", f"kitti:{folder}", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    ids = sorted(int(p.stem) for p in (out / "depth").glob("*.png"))
    pred = np.stack(
        [cv2.imread(str(out / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED) / 1000.0 for i in ids]
    )
    gt = np.stack([nearest_numpy(truth[i], pred.shape[1:]) for i in ids])
    want = numpy_protocol(pred, gt)
    assert printed["depth.frames"] == len(ids) == 8
    for key in DEPTH_METRICS:
        assert printed[f"depth.{key}"] == pytest.approx(want[key], rel=1e-4), key
    gt_dir = folder / "proj_depth/groundtruth/image_2"
    same = evaluate_depth_files(out / "depth", gt=gt_dir)
    assert same["depth.abs_rel"] == pytest.approx(printed["depth.abs_rel"], rel=1e-12)
    assert main(["eval", "--depth", str(out / "depth"), "--gt-depth", str(gt_dir)]) == 0
    table = capsys.readouterr().out
    assert "depth maps: 8 scored of 8" in table and f"{printed['depth.abs_rel']:.6f}" in table
    assert main(["eval", "--depth", str(out / "depth")]) == 2
    assert "--depth needs one ground truth" in capsys.readouterr().err
