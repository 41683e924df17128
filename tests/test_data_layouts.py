"""Each layout reads back frames, intrinsics, timestamps and GT poses exactly as written."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from gpa_adapt.data import (
    FrameSequence,
    ImageFileSequence,
    detect_layout,
    list_layouts,
    open_sequence,
    parse_spec,
    register_layout,
    windows,
)
from gpa_adapt.data.boreas import boreas_rotation
from gpa_adapt.data.brno import time_unit_scale
from gpa_adapt.data.sequence import _LAYOUTS
from test_data_support import (
    K_NATIVE,
    SIZE,
    kitti_projections,
    known_poses,
    rotation_x,
    rotation_y,
    rotation_z,
    textures,
    to_float,
    write_folder,
    write_image,
    write_kitti_dataset,
    write_video,
)

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def test_folder_reads_frames_in_natural_order_with_side_files(tmp_path):
    frames = write_folder(tmp_path, count=12)
    seq = open_sequence(tmp_path)
    assert isinstance(seq, FrameSequence) and detect_layout(tmp_path) == "folder"
    assert len(seq) == 12 and seq.name == tmp_path.name
    assert [p.name for p in seq.files[:3]] == ["frame0.png", "frame1.png", "frame2.png"]
    assert seq.files[10].name == "frame10.png"
    for i in (0, 2, 10, -1):
        assert torch.equal(seq.frame(i), to_float(frames)[i])
    assert seq.frame(0).dtype == torch.float32
    torch.testing.assert_close(seq.K.double(), torch.from_numpy(K_NATIVE), rtol=0, atol=1e-6)
    assert seq.timestamps.dtype == torch.float64
    torch.testing.assert_close(seq.timestamps, 100.0 + 0.05 * torch.arange(12, dtype=torch.float64))
    assert seq.gt_poses.dtype == torch.float64
    torch.testing.assert_close(seq.gt_poses, torch.from_numpy(known_poses(12)), rtol=0, atol=1e-12)


def test_folder_options_override_side_files_and_tum_poses_give_timestamps(tmp_path):
    frames = textures(5)
    for i, frame in enumerate(frames):
        write_image(tmp_path / f"{i:03d}.jpg", frame)
    poses = known_poses(5)
    rows = []
    for t, pose in zip(np.arange(5) * 0.2 + 7.0, poses):
        from gpa_adapt.geometry.se3 import matrix_to_quaternion

        q = matrix_to_quaternion(torch.from_numpy(pose[:3, :3]), order="xyzw").numpy()
        rows.append(" ".join(f"{v:.17g}" for v in [t, *pose[:3, 3], *q]))
    (tmp_path / "groundtruth.txt").write_text("\n".join(rows) + "\n")
    seq = open_sequence(str(tmp_path), K=[40.0, 41.0, 16.0, 12.0])
    assert torch.equal(seq.K, torch.tensor([[40.0, 0.0, 16.0], [0.0, 41.0, 12.0], [0.0, 0.0, 1.0]]))
    torch.testing.assert_close(seq.timestamps, 7.0 + 0.2 * torch.arange(5, dtype=torch.float64))
    torch.testing.assert_close(seq.gt_poses, torch.from_numpy(poses), rtol=0, atol=1e-9)
    assert (seq.frame(3) - to_float(frames)[3]).abs().mean() < 0.03  # JPEG is lossy
    by_fps = open_sequence(tmp_path, K=[40.0, 41.0, 16.0, 12.0], fps=4)
    torch.testing.assert_close(by_fps.timestamps, torch.arange(5, dtype=torch.float64) / 4)


def test_folder_greyscale_frames_are_replicated_and_fov_gives_centred_k(tmp_path):
    grey = textures(3)[..., 0]
    for i in range(3):
        write_image(tmp_path / f"{i}.png", grey[i])
    seq = open_sequence(tmp_path, fov_deg=90.0)
    frame = seq.frame(1)
    assert frame.shape == (3, *SIZE)
    assert torch.equal(frame[0], frame[1]) and torch.equal(frame[1], frame[2])
    assert torch.equal(frame[0], torch.from_numpy(grey[1]).float() / 255.0)
    torch.testing.assert_close(seq.K, torch.tensor([[16.0, 0.0, 15.5], [0.0, 16.0, 11.5], [0.0, 0.0, 1.0]]))
    torch.testing.assert_close(seq.timestamps, torch.arange(3, dtype=torch.float64) * 0.1)  # 10 Hz default


def test_opencv_yaml_and_json_intrinsics(tmp_path):
    write_folder(tmp_path / "a", count=3)
    (tmp_path / "a" / "intrinsics.yaml").unlink()
    (tmp_path / "a" / "intrinsics.yaml").write_text(
        "%YAML:1.0\n---\nimage_width: 32\nimage_height: 24\ncamera_matrix: !!opencv-matrix\n"
        "   rows: 3\n   cols: 3\n   dt: d\n   data: [ 30., 0., 15.3, 0., 28., 11.6, 0., 0., 1. ]\n"
    )
    torch.testing.assert_close(open_sequence(tmp_path / "a").K.double(), torch.from_numpy(K_NATIVE))
    write_folder(tmp_path / "b", count=3)
    (tmp_path / "b" / "intrinsics.yaml").unlink()
    (tmp_path / "b" / "intrinsics.json").write_text('{"K": [[30, 0, 15.3], [0, 28, 11.6], [0, 0, 1]]}')
    torch.testing.assert_close(open_sequence(tmp_path / "b").K.double(), torch.from_numpy(K_NATIVE))


def test_kitti_dataset_root_sequence_camera_and_poses(tmp_path):
    frames = write_kitti_dataset(tmp_path, count=12, sequence="04")
    assert detect_layout(tmp_path) == "kitti" and detect_layout(tmp_path / "sequences" / "04") == "kitti"
    seq = open_sequence(tmp_path, sequence=4)
    assert seq.name == "kitti-04-image_2" and len(seq) == 12
    assert torch.equal(seq.frame(5), to_float(frames)[5])
    projections = kitti_projections()
    torch.testing.assert_close(seq.K.double(), torch.from_numpy(projections["P2"][:, :3]))
    torch.testing.assert_close(seq.timestamps, 0.103 * torch.arange(12, dtype=torch.float64))
    torch.testing.assert_close(seq.gt_poses, torch.from_numpy(known_poses(12, seed=4)), rtol=0, atol=1e-12)
    grey = open_sequence(tmp_path / "sequences" / "04", camera=0)
    torch.testing.assert_close(grey.K.double(), torch.from_numpy(projections["P0"][:, :3]))
    frame = grey.frame(0)
    assert torch.equal(frame[0], frame[2])
    # lever arm: image_2 sits -0.06 m along x of cam0 (P2[0, 3] = 0.06 fx)
    moved = open_sequence(tmp_path / "sequences" / "04", lever_arm=True)
    offset = torch.eye(4, dtype=torch.float64)
    offset[0, 3] = -0.06
    torch.testing.assert_close(moved.gt_poses, seq.gt_poses @ offset)


def test_synth_render_and_write_kitti_round_trip(tmp_path):
    synth = pytest.importorskip("gpa_adapt.synth")
    rendered = open_sequence("synth:clear?frames=3&size=16x40&seed=2")
    assert isinstance(rendered, synth.SynthSequence) and rendered.name == "synth-clear-seed2"
    assert rendered.frame(0).shape == (3, 16, 40)
    assert open_sequence(rendered) is rendered
    folder = synth.write_kitti(rendered, tmp_path, name="00")
    seq = open_sequence(folder)
    assert len(seq) == 3
    for i in range(3):
        assert (seq.frame(i) - rendered.frame(i)).abs().max() <= 0.5 / 255 + 1e-6  # 8-bit quantisation
    torch.testing.assert_close(seq.K, rendered.K.float(), rtol=0, atol=1e-5)
    torch.testing.assert_close(seq.timestamps, rendered.timestamps, rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(seq.gt_poses, rendered.gt_poses, rtol=0, atol=1e-9)
    spec = parse_spec("synth:urban?frames=40&seed=3&size=16x40")
    assert spec == ("synth", "urban", {"frames": 40, "seed": 3, "size": "16x40"})


@pytest.mark.kitti
@pytest.mark.skipif(not SHARED_DATA.is_dir(), reason="../shared/data (KITTI clips) is not present")
def test_kitti_06_clip_variant():
    clip = SHARED_DATA / "kitti-06-clip"
    seq = open_sequence(clip)
    assert len(seq) == 51 and seq.name == "kitti-06-clip-image_l"
    expected_K = torch.tensor([[707.0912, 0.0, 601.8873], [0.0, 707.0912, 183.1104], [0.0, 0.0, 1.0]])
    torch.testing.assert_close(seq.K, expected_K)
    torch.testing.assert_close(seq.timestamps, torch.arange(51, dtype=torch.float64) * 0.1)
    # the trajectory reader snaps the file's 1e-6-rounded rotations to the nearest rotation
    torch.testing.assert_close(seq.gt_poses[0], torch.eye(4, dtype=torch.float64), rtol=0, atol=1e-6)
    first = (clip / "poses.txt").read_text().splitlines()[50].split()
    torch.testing.assert_close(
        seq.gt_poses[50, :3].reshape(-1), torch.tensor([float(v) for v in first], dtype=torch.float64)
    )
    frame = seq.frame(0)
    assert frame.shape == (3, 370, 1226) and torch.equal(frame[0], frame[1])
    window = next(iter(windows(seq, window=10, resize="keep_aspect")))
    assert window["images"].shape == (10, 3, 154, 518)
    sx, sy = 518 / 1226, 154 / 370
    torch.testing.assert_close(window["intrinsics"][0, 0], torch.tensor(707.0912 * sx))
    torch.testing.assert_close(window["intrinsics"][1, 1], torch.tensor(707.0912 * sy))
    torch.testing.assert_close(window["intrinsics"][0, 2], torch.tensor((601.8873 + 0.5) * sx - 0.5))
    torch.testing.assert_close(window["intrinsics"][1, 2], torch.tensor((183.1104 + 0.5) * sy - 0.5))


def assert_video_matches(decoded: torch.Tensor, reference: torch.Tensor) -> None:
    """Lossy codec: each decoded frame is close to its source and closer to it than to any other."""
    errors = (decoded[:, None] - reference[None]).abs().mean(dim=(2, 3, 4))
    assert float(errors.diagonal().max()) < 0.05
    assert torch.equal(errors.argmin(dim=1), torch.arange(len(decoded)))


def _boreas_rotation_reference(roll: float, pitch: float, heading: float) -> np.ndarray:
    return (rotation_z(heading) @ rotation_y(pitch) @ rotation_x(roll)).T


def write_boreas(root: Path, count: int = 6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fake Boreas sequence from known poses: (frames, absolute poses, times in µs)."""
    frames = textures(count, seed=5)
    times_us = 1_606_417_230_000_000 + np.arange(count, dtype=np.int64) * 100_137
    rng = np.random.default_rng(6)
    angles = np.stack(
        [0.02 * rng.standard_normal(count), 0.03 * rng.standard_normal(count), 1.1 + 0.05 * np.arange(count)],
        1,
    )
    positions = np.array([623_456.789, 4_801_234.567, 171.25]) + np.cumsum(rng.normal(0, 1.0, (count, 3)), 0)
    poses = np.tile(np.eye(4), (count, 1, 1))
    for i in range(count):
        poses[i, :3, :3] = _boreas_rotation_reference(*angles[i])
        poses[i, :3, 3] = positions[i]
    for i, t in enumerate(times_us):
        write_image(root / "camera" / f"{t}.png", frames[i])
    (root / "calib").mkdir()
    (root / "calib" / "P_camera.txt").write_text(
        "30.0 0.0 15.3 0.0\n0.0 28.0 11.6 0.0\n0.0 0.0 1.0 0.0\n0.0 0.0 0.0 1.0\n"
    )
    (root / "applanix").mkdir()
    header = "GPSTime,easting,northing,altitude,vel_east,vel_north,vel_up,roll,pitch,heading," + (
        "angvel_z,angvel_y,angvel_x"
    )
    lines = [header]
    for i in reversed(range(count)):  # row order must not matter
        r, p, h = (float(a) for a in angles[i])
        e, n, a = positions[i]
        lines.append(f"{times_us[i]},{e:.6f},{n:.6f},{a:.6f},1.0,2.0,0.0,{r!r},{p!r},{h!r},0,0,0")
    (root / "applanix" / "camera_poses.csv").write_text("\n".join(lines) + "\n")
    return frames, poses, times_us


def test_boreas_rotation_convention_hand_case():
    c, s = np.cos(0.3), np.sin(0.3)
    heading_only = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(boreas_rotation([0.0], [0.0], [0.3])[0], heading_only, atol=1e-15)
    roll_only = np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
    np.testing.assert_allclose(boreas_rotation([0.3], [0.0], [0.0])[0], roll_only, atol=1e-15)


def test_boreas_layout_recentres_utm_poses_in_float64(tmp_path):
    frames, poses, times_us = write_boreas(tmp_path, count=6)
    assert detect_layout(tmp_path) == "boreas"
    seq = open_sequence(tmp_path)
    assert len(seq) == 6 and torch.equal(seq.frame(4), to_float(frames)[4])
    torch.testing.assert_close(seq.K.double(), torch.from_numpy(K_NATIVE))
    assert torch.equal(seq.timestamps, torch.from_numpy(times_us / 1e6))
    assert seq.timestamps[1] - seq.timestamps[0] == pytest.approx(0.100137, abs=1e-6)
    expected = poses.copy()
    expected[:, :3, 3] -= poses[0, :3, 3]
    np.testing.assert_allclose(seq.origin, np.round(poses[0, :3, 3], 6), atol=1e-9)
    torch.testing.assert_close(
        seq.gt_poses[:, :3, :3], torch.from_numpy(expected[:, :3, :3]), rtol=0, atol=1e-12
    )
    # positions were written with 6 decimals: recentred values agree to that precision
    torch.testing.assert_close(
        seq.gt_poses[:, :3, 3], torch.from_numpy(expected[:, :3, 3]), rtol=0, atol=2e-6
    )
    assert float(seq.gt_poses[:, :3, 3].abs().max()) < 100.0
    window = next(iter(windows(seq, window=4)))
    rel = np.linalg.inv(expected[0]) @ expected[:4]
    torch.testing.assert_close(window["poses"], torch.from_numpy(rel).float(), rtol=0, atol=1e-5)


def test_video_file_frames_stride_range_and_random_access(tmp_path):
    frames = textures(20, size=(48, 64), seed=7)
    path = tmp_path / "drive.mp4"
    write_video(path, frames, fps=10.0)
    (tmp_path / "drive.yaml").write_text("fx: 50\nfy: 50\ncx: 31.5\ncy: 23.5\nwidth: 64\nheight: 48\n")
    assert detect_layout(path) == "video"
    seq = open_sequence(path)
    assert len(seq) == 20 and seq.name == "drive"
    torch.testing.assert_close(seq.K, torch.tensor([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]]))
    assert torch.equal(seq.timestamps, torch.arange(20, dtype=torch.float64) / 10.0)
    sequential = [seq.frame(i) for i in range(20)]
    assert_video_matches(torch.stack(sequential), to_float(frames))
    for i in (13, 2, 19, 2, 7):  # seeks back and forth give the same decoded frame
        assert torch.equal(seq.frame(i), sequential[i])
    part = open_sequence(path, stride=3, start=0.45, end=1.6)
    assert part.frame_indices.tolist() == [5, 8, 11, 14]
    torch.testing.assert_close(part.timestamps, torch.tensor([0.5, 0.8, 1.1, 1.4], dtype=torch.float64))
    assert torch.equal(part.frame(1), sequential[8])
    revived = pickle.loads(pickle.dumps(part))
    assert revived.reader._capture is None and torch.equal(revived.frame(2), sequential[11])


def test_mjpg_avi_with_explicit_k(tmp_path):
    frames = textures(6, size=(32, 48), seed=8)
    write_video(tmp_path / "clip.avi", frames, fps=5.0)
    seq = open_sequence(tmp_path / "clip.avi", K=[[40, 0, 24], [0, 40, 16], [0, 0, 1]], fps=25)
    assert len(seq) == 6 and torch.equal(seq.timestamps, torch.arange(6, dtype=torch.float64) / 25)
    assert_video_matches(torch.stack([seq.frame(i) for i in range(6)]), to_float(frames))


def test_brno_recording_video_timestamps_and_no_gt(tmp_path):
    frames = textures(8, size=(40, 64), seed=9)
    write_video(tmp_path / "camera_left_front" / "video.mp4", frames, fps=10.0)
    write_video(tmp_path / "camera_right_front" / "video.mp4", frames[::-1].copy(), fps=10.0)
    system_ns = 1_568_035_613_143_143_082 + np.arange(8, dtype=np.int64) * 99_876_543
    (tmp_path / "camera_left_front" / "timestamps.txt").write_text(
        "".join(f"{t}, {i}, {t - 12345}\n" for i, t in enumerate(system_ns))
    )
    (tmp_path / "calibrations").mkdir()
    (tmp_path / "calibrations" / "camera_left_front.yaml").write_text(  # the published format
        "width: 64\n\nheight: 40\n\nintrinsic: [4.55e+01, 0.0, 3.21e+01,\n  0.0, 4.56e+01, 1.99e+01,\n"
        "  0.0, 0.0, 1.0]\n\ndist: [0.0, 0.0, 0.0, 0.0, 0.0]\n"
    )
    assert detect_layout(tmp_path) == "brno"
    seq = open_sequence(tmp_path)
    assert seq.gt_poses is None and len(seq) == 8 and seq.name.endswith("camera_left_front")
    torch.testing.assert_close(seq.K, torch.tensor([[45.5, 0.0, 32.1], [0.0, 45.6, 19.9], [0.0, 0.0, 1.0]]))
    steps = torch.diff(seq.timestamps)
    torch.testing.assert_close(steps, torch.full((7,), 0.099876543, dtype=torch.float64), rtol=0, atol=1e-6)
    assert float(seq.timestamps[0]) == pytest.approx(1_568_035_613.143143082, abs=1e-6)
    assert_video_matches(torch.stack([seq.frame(i) for i in range(8)]), to_float(frames))
    window = next(iter(windows(seq, window=4)))
    assert "poses" not in window and window["images"].shape == (4, 3, 40, 64)
    assert time_unit_scale("ns") == 1e-9 and time_unit_scale("s") == 1.0


def test_custom_layout_registration_and_detection(tmp_path):
    marker = tmp_path / "scene.mine"
    marker.write_text("3")

    @register_layout("mine-test")
    class MineLayout:
        @classmethod
        def detect(cls, path: Path) -> bool:
            return path.suffix == ".mine"

        @classmethod
        def open(cls, path: Path, *, scale: float = 1.0):
            frames = [(tmp_path / f"{i}.png") for i in range(int(path.read_text()))]
            for i, file in enumerate(frames):
                write_image(file, textures(1, seed=i)[0])
            K = torch.tensor([[scale, 0.0, 1.0], [0.0, scale, 1.0], [0.0, 0.0, 1.0]])
            return ImageFileSequence(frames, K, torch.arange(3, dtype=torch.float64), None, "mine")

    try:
        assert detect_layout(marker) == "mine-test" and "mine-test" in list_layouts()
        seq = open_sequence(marker, scale=9.0)
        assert len(seq) == 3 and float(seq.K[0, 0]) == 9.0
        assert open_sequence({"path": str(marker), "layout": "mine-test"}).name == "mine"
        assert open_sequence(f"mine-test:{marker}?scale=2.5").K[0, 0] == 2.5
    finally:
        _LAYOUTS.pop("mine-test")
