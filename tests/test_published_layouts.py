"""Brno Urban and Boreas read from their files as published.

Brno: the real ``camera_left_front.yaml`` of the published calibrations is read from
``../shared/data/brno-calibration-sample`` (no licence: never copied into the project; the test skips
only when that folder is absent); the other Brno tests write their own files in the same format.
Boreas: 300 real rows of a devkit ``applanix/camera_poses.csv`` (BSD-3, ``tests/data/boreas-devkit-sample``
with its SOURCE.md); the expected poses are built here from the formula written in that note, not
from the reader.
"""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

from gpa_adapt.data import open_sequence, windows
from gpa_adapt.data.distortion import LensDistortion
from gpa_adapt.data.undistort import UndistortedSequence
from gpa_adapt.errors import ConfigError, DataError
from test_data_support import textures, write_image, write_video

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
BRNO_SAMPLE = SHARED_DATA / "brno-calibration-sample"
BOREAS_SAMPLE = Path(__file__).resolve().parent / "data" / "boreas-devkit-sample"
SYSTEM_NS = 1_568_035_613_143_143_082


def write_brno_recording(
    root: Path,
    size: tuple[int, int],
    count: int = 3,
    step_ns: int = 99_876_543,
    calibration: str | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """A recording ``root/camera_left_front/{video.mp4, timestamps.txt}`` (+ calibration text); frames, ns."""
    frames = textures(count, size=size, seed=11)
    write_video(root / "camera_left_front" / "video.mp4", frames, fps=10.0)
    stamps = SYSTEM_NS + np.arange(count, dtype=np.int64) * step_ns
    (root / "camera_left_front" / "timestamps.txt").write_text(
        "".join(f"{t}, {i + 7}, {t - 4_321_000}\n" for i, t in enumerate(stamps))
    )
    if calibration is not None:
        (root / "calibrations").mkdir(parents=True, exist_ok=True)
        (root / "calibrations" / "camera_left_front.yaml").write_text(calibration)
    return frames, stamps


def brno_yaml(width: int, height: int, K: np.ndarray, dist: list[float]) -> str:
    """A calibration in the layout of the published files (keys, 3x3 row-major list, 5 coefficients)."""
    numbers = ", ".join(f"{v:.16e}" for v in K.reshape(-1))
    coefficients = ", ".join(f"{v:.16e}" for v in dist)
    return f"width: {width}\n\nheight: {height}\n\nintrinsic: [{numbers}]\n\ndist: [{coefficients}]\n"


def check_undistortion_by_forward_model(seq: UndistortedSequence, K: np.ndarray, dist: np.ndarray) -> None:
    """Output pixel -> ray through the new K -> ``cv2.projectPoints`` onto the recorded frame: same colour.

    Checked on every 3rd row and column plus the last ones (the border decides validity).
    """
    height, width = seq.image_size
    rows = np.unique(np.r_[np.arange(0, height, 3), height - 1])
    cols = np.unique(np.r_[np.arange(0, width, 3), width - 1])
    v, u = np.meshgrid(rows.astype(np.float64), cols.astype(np.float64), indexing="ij")
    pixels = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)
    rays = pixels @ np.linalg.inv(seq.K.double().numpy()).T
    projected = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, dist)[0].reshape(*u.shape, 2)
    assert projected[..., 0].min() >= -1e-3 and projected[..., 0].max() <= width - 1 + 1e-3
    assert projected[..., 1].min() >= -1e-3 and projected[..., 1].max() <= height - 1 + 1e-3
    map_x, map_y = projected[..., 0].astype(np.float32), projected[..., 1].astype(np.float32)
    for index in range(len(seq)):
        raw = seq.base.frame_array(index).astype(np.float32)
        expected = cv2.remap(raw, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        got = seq.frame_array(index)[rows[:, None], cols[None, :]].astype(np.float32)
        error = np.abs(got - expected)
        assert error.mean() < 0.5 and error.max() <= 3.0, (error.mean(), error.max())  # 8-bit levels


@pytest.mark.skipif(not BRNO_SAMPLE.is_dir(), reason="shared Brno calibration sample not available")
def test_brno_reads_the_published_calibration_exactly_and_undistorts(tmp_path):
    published = yaml.safe_load((BRNO_SAMPLE / "camera_left_front.yaml").read_text())
    K = np.asarray(published["intrinsic"], dtype=np.float64).reshape(3, 3)
    dist = np.asarray(published["dist"], dtype=np.float64)
    assert (published["width"], published["height"]) == (1920, 1200) and dist.shape == (5,)
    _, stamps = write_brno_recording(tmp_path, (1200, 1920), count=2)
    seq = open_sequence(tmp_path, calibration=BRNO_SAMPLE)  # the folder of published calibrations
    assert isinstance(seq, UndistortedSequence) and seq.gt_poses is None
    torch.testing.assert_close(seq.K_distorted, torch.from_numpy(K).float(), rtol=0, atol=0)
    assert seq.distortion == LensDistortion("radtan", tuple(dist.tolist()))
    K_new = seq.K.double().numpy()
    assert K_new[0, 0] > 0.9 * K[0, 0] and abs(K_new[0, 2] - 959.5) < 10 and abs(K_new[1, 2] - 599.5) < 30
    check_undistortion_by_forward_model(seq, K, dist)
    torch.testing.assert_close(seq.timestamps, torch.from_numpy(stamps / 1e9), rtol=0, atol=1e-6)
    window = next(iter(windows(seq, window=2, resize="keep_aspect")))
    assert window["images"].shape == (2, 3, 322, 518) and "poses" not in window
    sx, sy = 518 / 1920, 322 / 1200
    expected_K = torch.tensor(
        [
            [K_new[0, 0] * sx, 0, (K_new[0, 2] + 0.5) * sx - 0.5],
            [0, K_new[1, 1] * sy, (K_new[1, 2] + 0.5) * sy - 0.5],
            [0, 0, 1],
        ]
    )
    torch.testing.assert_close(window["intrinsics"], expected_K.float())


def test_brno_files_in_the_published_format(tmp_path):
    K = np.array([[45.5, 0.0, 31.7], [0.0, 45.6, 19.9], [0.0, 0.0, 1.0]])
    dist = [-0.16, 0.1, -2e-4, 3e-4, -0.02]
    _, stamps = write_brno_recording(tmp_path, (40, 64), count=4, calibration=brno_yaml(64, 40, K, dist))
    seq = open_sequence(tmp_path)
    assert isinstance(seq, UndistortedSequence) and seq.name.endswith("camera_left_front")
    torch.testing.assert_close(seq.K_distorted.double(), torch.from_numpy(K), rtol=0, atol=1e-5)
    assert seq.distortion.coeffs == tuple(dist) and seq.frame(0).shape == (3, 40, 64)
    check_undistortion_by_forward_model(seq, K, np.array(dist))
    # Documented unit: nanoseconds; the other columns (sequence number, camera clock) are not times.
    assert torch.equal(seq.timestamps, torch.from_numpy(stamps.astype(np.float64) * 1e-9))
    steps = torch.diff(seq.timestamps)
    torch.testing.assert_close(steps, torch.full((3,), 0.099876543, dtype=torch.float64), rtol=0, atol=1e-6)
    # time_unit= reads a file converted to another unit.
    (tmp_path / "camera_left_front" / "timestamps.txt").write_text(
        "".join(f"{1.5e9 + 0.1 * i}, {i}, 0\n" for i in range(4))
    )
    seconds = open_sequence(tmp_path, time_unit="s")
    torch.testing.assert_close(seconds.timestamps, 1.5e9 + 0.1 * torch.arange(4, dtype=torch.float64))
    # K= (with dist=, none by default) replaces the calibration file: e.g. already rectified frames.
    rectified = open_sequence(tmp_path, K=K, time_unit="s")
    assert not isinstance(rectified, UndistortedSequence) and np.array_equal(
        rectified.frame_array(2), rectified.reader.read(2)
    )
    assert open_sequence(tmp_path, K=K, dist=dist, time_unit="s").distortion.coeffs == tuple(dist)


def test_brno_calibration_mistakes_name_the_file_and_key(tmp_path):
    K = np.array([[45.5, 0.0, 31.7], [0.0, 45.6, 19.9], [0.0, 0.0, 1.0]])
    good = brno_yaml(64, 40, K, [-0.16, 0.1, 0.0, 0.0, -0.02])
    write_brno_recording(tmp_path, (40, 64), count=3, calibration=good)
    calib = tmp_path / "calibrations" / "camera_left_front.yaml"
    cases = {
        good.replace("dist:", "distortion:"): r"camera_left_front\.yaml misses key\(s\) \['dist'\]; expected "
        r"width, height, intrinsic",
        good.replace("width: 64", "width: 64.5"): r"camera_left_front\.yaml key 'width': expected a positive "
        r"integer, got 64\.5",
        good.replace(
            "intrinsic: [", "intrinsic: [1.0, "
        ): r"camera_left_front\.yaml key 'intrinsic': expected "
        r"9 numbers \(3x3 row-major\)",
        good.replace(
            "dist: [", "dist: [.nan, "
        ): r"camera_left_front\.yaml key 'dist': a radtan distortion needs "
        r"4, 5 or 8 coefficients",
        good.replace("width: 64", "width: 640"): r"camera_left_front\.yaml is for 640x40 images but "
        r".*video\.mp4 is 64x40",
        good.replace("intrinsic: [4.55", "intrinsic: [-4.55"): r"camera_left_front\.yaml key 'intrinsic': "
        r"focal lengths must be positive",
        "width: 64\nheight: [40\n": r"Brno calibration file .*camera_left_front\.yaml is not valid yaml",
    }
    for text, message in cases.items():
        calib.write_text(text)
        with pytest.raises(DataError, match=message):
            open_sequence(tmp_path)
    calib.write_text(good.replace("dist: [-1.6000000000000000e-01", "dist: [.nan"))
    with pytest.raises(
        DataError, match=r"camera_left_front\.yaml key 'dist': distortion coefficients must be finite"
    ):
        open_sequence(tmp_path)
    calib.write_text(good)
    with pytest.raises(
        DataError, match=r"Brno calibration file .*nowhere\.yaml does not exist \(option calibration="
    ):
        open_sequence(tmp_path, calibration=tmp_path / "nowhere.yaml")
    with pytest.raises(ConfigError, match=r"dist=/dist_model= go with K=; the calibration file has its own"):
        open_sequence(tmp_path, dist=[0.1, 0, 0, 0])
    with pytest.raises(ConfigError, match=r"option dist: a radtan distortion needs 4, 5 or 8 coefficients"):
        open_sequence(tmp_path, K=K, dist=[0.1, 0.2])
    with pytest.raises(ConfigError, match=r"time_unit must be one of \['ms', 'ns', 's', 'us'\], got 'auto'"):
        open_sequence(tmp_path, time_unit="auto")


def test_brno_timestamps_in_another_unit_are_refused_not_guessed(tmp_path):
    K = np.array([[45.5, 0.0, 31.7], [0.0, 45.6, 19.9], [0.0, 0.0, 1.0]])
    write_brno_recording(tmp_path, (40, 64), count=3, calibration=brno_yaml(64, 40, K, [0.0] * 5))
    times = tmp_path / "camera_left_front" / "timestamps.txt"
    times.write_text("1568035613.143, 0, 1\n1568035613.243, 1, 2\n1568035613.343, 2, 3\n")  # seconds
    with pytest.raises(
        DataError,
        match=r"timestamps\.txt: read as ns \(time_unit='ns'\) the frames are a median 1e-10 s apart",
    ):
        open_sequence(tmp_path)
    write_brno_recording(tmp_path, (40, 64), count=3)  # nanoseconds again
    with pytest.raises(
        DataError, match=r"read as us \(time_unit='us'\) the frames are a median 99\.9 s apart"
    ):
        open_sequence(tmp_path, time_unit="us")


def boreas_rows() -> list[dict[str, str]]:
    with open(BOREAS_SAMPLE / "applanix" / "camera_poses.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def devkit_pose(row: dict[str, str]) -> np.ndarray:
    """``T_enu_camera`` as SOURCE.md writes the devkit's convention: C = roll(r) @ pitch(p) @ yaw(y)."""
    r, p, y = float(row["roll"]), float(row["pitch"]), float(row["heading"])
    roll = np.array([[1, 0, 0], [0, np.cos(r), np.sin(r)], [0, -np.sin(r), np.cos(r)]])
    pitch = np.array([[np.cos(p), 0, -np.sin(p)], [0, 1, 0], [np.sin(p), 0, np.cos(p)]])
    yaw = np.array([[np.cos(y), np.sin(y), 0], [-np.sin(y), np.cos(y), 0], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, :3] = roll @ pitch @ yaw
    pose[:3, 3] = [float(row["easting"]), float(row["northing"]), float(row["altitude"])]
    return pose


def test_boreas_poses_and_times_on_real_devkit_rows(tmp_path):
    rows = boreas_rows()
    assert len(rows) == 300
    shutil.copytree(BOREAS_SAMPLE / "calib", tmp_path / "calib")
    shutil.copytree(BOREAS_SAMPLE / "applanix", tmp_path / "applanix")
    dummy = np.zeros((4, 6, 3), dtype=np.uint8)
    for row in rows:
        write_image(tmp_path / "camera" / f"{row['GPSTime']}.png", dummy)
    seq = open_sequence(tmp_path)
    assert len(seq) == 300
    gps_us = np.array([int(row["GPSTime"]) for row in rows])
    assert torch.equal(seq.timestamps, torch.from_numpy(gps_us / 1e6))
    assert np.median(np.diff(gps_us)) == pytest.approx(100_000, abs=1_000)  # 10 Hz
    expected = np.stack([devkit_pose(row) for row in rows])
    got = seq.gt_poses.numpy().copy()
    np.testing.assert_allclose(got[:, :3, :3], expected[:, :3, :3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[:, :3, 3] + seq.origin, expected[:, :3, 3], rtol=0, atol=1e-6)
    np.testing.assert_allclose(seq.origin, expected[0, :3, 3], rtol=0, atol=0)
    # The convention makes an OpenCV camera (z forward, y down): z follows the applanix velocity.
    velocity = np.array([[float(row[k]) for k in ("vel_east", "vel_north", "vel_up")] for row in rows])
    moving = np.linalg.norm(velocity, axis=1) > 2.0
    assert moving.sum() > 100
    forward = np.einsum("ni,ni->n", expected[moving, :3, 2], velocity[moving]) / np.linalg.norm(
        velocity[moving], axis=1
    )
    assert forward.min() > 0.99 and (expected[:, 2, 1] < -0.99).all()
    travelled = np.linalg.norm(np.diff(got[:, :3, 3], axis=0), axis=1).sum()
    assert 100 < travelled < 140  # SOURCE.md: about 118 m in 30 s
    torch.testing.assert_close(
        seq.K.double(),
        torch.tensor([[1460.98, 0, 1230.0], [0, 1460.93, 1035.08], [0, 0, 1]], dtype=torch.float64),
    )
    window = next(iter(windows(seq, window=5, step=10)))
    relative = np.linalg.inv(expected[0]) @ expected[0:41:10]
    torch.testing.assert_close(window["poses"], torch.from_numpy(relative).float(), rtol=0, atol=1e-4)
