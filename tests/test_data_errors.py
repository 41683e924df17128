"""Every kind of bad input fails before training with a DataError/ConfigError that names the culprit."""

from __future__ import annotations

import re

import pytest

from gpa_adapt.data import VideoWindowDataModule, open_sequence, windows
from gpa_adapt.errors import ConfigError, DataError
from test_data_support import textures, write_folder, write_image, write_kitti_dataset, write_video


def test_missing_and_empty_folders(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        open_sequence(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="cannot tell the layout"):
        open_sequence(tmp_path / "empty")
    with pytest.raises(DataError, match=r"contains no \.png/\.jpg/\.jpeg frames"):
        open_sequence(tmp_path / "empty", layout="folder")


def test_corrupt_and_truncated_images_are_named_at_open(tmp_path):
    write_folder(tmp_path, count=6)
    (tmp_path / "frame3.png").write_bytes(b"not an image at all")
    with pytest.raises(DataError, match=r"frame3\.png \(frame 3\) has no valid PNG/JPEG header"):
        open_sequence(tmp_path)
    write_image(tmp_path / "frame3.png", textures(1)[0])
    data = (tmp_path / "frame4.png").read_bytes()
    (tmp_path / "frame4.png").write_bytes(data[: len(data) // 2])  # header intact, pixels cut
    with pytest.raises(DataError, match=r"cannot decode image .*frame4\.png \(frame 4\)"):
        open_sequence(tmp_path)
    seq = open_sequence(tmp_path, check="lazy")
    with pytest.raises(DataError, match=r"cannot decode image .*frame4\.png \(frame 4\)"):
        seq.frame(4)
    with pytest.raises(DataError, match=r"frame4\.png"):
        open_sequence(tmp_path, check="full")
    (tmp_path / "frame0.png").write_bytes(b"")
    with pytest.raises(DataError, match=r"frame0\.png \(frame 0\) is empty \(0 bytes\)"):
        open_sequence(tmp_path)


def test_frames_of_different_sizes(tmp_path):
    write_folder(tmp_path, count=5)
    write_image(tmp_path / "frame2.png", textures(1, size=(24, 40))[0])
    with pytest.raises(DataError, match=r"frame2\.png \(frame 2\) is 40x24 \(WxH\) but frame0\.png is 32x24"):
        open_sequence(tmp_path)
    lazy = open_sequence(tmp_path, check="lazy")
    lazy.frame(1)
    with pytest.raises(DataError, match=r"frame2\.png \(frame 2\) is 40x24 \(WxH\) but the sequence"):
        lazy.frame(2)
    with pytest.raises(ConfigError, match="check must be one of"):
        open_sequence(tmp_path, check="sometimes")


def test_missing_or_malformed_intrinsics(tmp_path):
    write_folder(tmp_path, count=3)
    (tmp_path / "intrinsics.yaml").unlink()
    with pytest.raises(DataError, match=r"no intrinsics; put one of .*or pass K="):
        open_sequence(tmp_path)
    (tmp_path / "intrinsics.yaml").write_text("fx: 30\nfy: 30\ncx: 15\n")
    with pytest.raises(DataError, match=r"intrinsics\.yaml: has fx but misses \['cy'\]"):
        open_sequence(tmp_path)
    (tmp_path / "intrinsics.yaml").write_text("fx: 30\nfy: 30\ncx: 15\ncy: 11\nwidth: 64\nheight: 48\n")
    with pytest.raises(DataError, match=r"is for 64x48 \(WxH\) images but the frames .* are 32x24"):
        open_sequence(tmp_path)
    (tmp_path / "intrinsics.yaml").write_text("fx: [30\n")
    with pytest.raises(DataError, match=r"intrinsics\.yaml is not valid yaml"):
        open_sequence(tmp_path)
    with pytest.raises(DataError, match="focal lengths must be positive"):
        open_sequence(tmp_path, K=[-5.0, 5.0, 1.0, 1.0])
    with pytest.raises(DataError, match=r"expected a 3x3 matrix, 9 numbers or \[fx, fy, cx, cy\]"):
        open_sequence(tmp_path, K=[1.0, 2.0])


def test_kitti_calibration_errors_name_the_line(tmp_path):
    write_kitti_dataset(tmp_path, count=4, sequence="00")
    seq_dir = tmp_path / "sequences" / "00"
    calib = seq_dir / "calib.txt"
    lines = calib.read_text().splitlines()
    calib.write_text("\n".join([lines[0], lines[1], "P2: 1 2 3 4 5 6 7 8 9 10 11", *lines[3:]]) + "\n")
    with pytest.raises(DataError, match=r"calib\.txt line 3: expected 12 numbers for 'P2' .* got 11"):
        open_sequence(seq_dir)
    calib.write_text("\n".join([lines[0], "P1: 1 2 x 4 5 6 7 8 9 10 11 12", *lines[2:]]) + "\n")
    with pytest.raises(DataError, match=r"calib\.txt line 2: expected numbers"):
        open_sequence(seq_dir)
    calib.write_text("\n".join([lines[0], lines[1]]) + "\n")
    with pytest.raises(DataError, match=r"has no P2 line for image_2; found \['P0', 'P1'\]"):
        open_sequence(seq_dir)
    calib.unlink()
    with pytest.raises(DataError, match=r"has no calib\.txt"):
        open_sequence(seq_dir)
    with pytest.raises(DataError, match=r"has no image_3 folder; found \['0', '2'\]"):
        open_sequence(seq_dir, camera=3, K=[1, 1, 0, 0])
    with pytest.raises(ConfigError, match=r"needs sequence= one of \['00'\]"):
        open_sequence(tmp_path)


def test_poses_file_length_mismatch_and_malformed_pose_line(tmp_path):
    write_folder(tmp_path, count=6)
    poses = (tmp_path / "poses.txt").read_text().splitlines()
    (tmp_path / "poses.txt").write_text("\n".join(poses[:5]) + "\n")
    with pytest.raises(DataError, match=r"poses\.txt: has 5 poses but the sequence has 6 frames"):
        open_sequence(tmp_path)
    (tmp_path / "poses.txt").write_text("\n".join([*poses[:2], "1 2 3", *poses[3:]]) + "\n")
    with pytest.raises(DataError, match=r"poses\.txt:3: 3 numbers"):
        open_sequence(tmp_path)


def test_non_monotonic_and_malformed_timestamps(tmp_path):
    write_folder(tmp_path, count=5)
    (tmp_path / "times.txt").write_text("0.0\n0.1\n0.3\n0.2\n0.4\n")
    with pytest.raises(
        DataError, match=r"times\.txt: timestamps are not strictly increasing: frame 3 has 0\.2"
    ):
        open_sequence(tmp_path)
    (tmp_path / "times.txt").write_text("0.0\n0.1\nabc\n0.3\n0.4\n")
    with pytest.raises(DataError, match=r"times\.txt line 3: expected numbers, got 'abc'"):
        open_sequence(tmp_path)
    (tmp_path / "times.txt").write_text("0.0\n0.1\n0.2\n")
    with pytest.raises(DataError, match=r"times\.txt: has 3 timestamps but the sequence has 5 frames"):
        open_sequence(tmp_path)


def test_video_that_opencv_cannot_open_and_empty_time_range(tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00" * 100)
    with pytest.raises(DataError, match=r"OpenCV cannot open video .*broken\.mp4"):
        open_sequence(bad, K=[10, 10, 5, 5])
    good = tmp_path / "ok.mp4"
    write_video(good, textures(5, size=(32, 48)), fps=10)
    with pytest.raises(DataError, match=r"no intrinsics"):
        open_sequence(good)
    with pytest.raises(DataError, match="selects no frames"):
        open_sequence(good, K=[10, 10, 5, 5], start=3.0)
    with pytest.raises(ConfigError, match="stride must be a positive integer"):
        open_sequence(good, K=[10, 10, 5, 5], stride=0)


def test_brno_timestamp_count_must_match_video(tmp_path):
    write_video(tmp_path / "camera_left_front" / "video.mp4", textures(4, size=(32, 48)), fps=10)
    (tmp_path / "camera_left_front" / "timestamps.txt").write_text("1, 0, 1\n2, 1, 2\n3, 2, 3\n")
    with pytest.raises(DataError, match=r"timestamps\.txt has 3 lines but .*video\.mp4 has 4 frames"):
        open_sequence(tmp_path, K=[10, 10, 5, 5])
    (tmp_path / "camera_left_front" / "timestamps.txt").write_text(
        "".join(f"{1_568_035_613_143_143_082 + i * 100_000_000}, {i}, {i}\n" for i in range(4))
    )
    with pytest.raises(DataError, match=r"has no calibrations/camera_left_front\.yaml; pass calibration="):
        open_sequence(tmp_path)
    with pytest.raises(DataError, match=r"has no camera_ir/video\.mp4; found \['camera_left_front'\]"):
        open_sequence(tmp_path, camera="ir")


def test_boreas_csv_problems(tmp_path):
    from test_data_layouts import write_boreas

    write_boreas(tmp_path, count=4)
    csv = tmp_path / "applanix" / "camera_poses.csv"
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(
        DataError, match=r"camera_poses\.csv has no pose for 1 camera frame\(s\), first \d+\.png"
    ):
        open_sequence(tmp_path)
    csv.write_text("\n".join([lines[0].replace("heading", "yaw"), *lines[1:]]) + "\n")
    with pytest.raises(DataError, match=r"camera_poses\.csv line 1: header misses columns \['heading'\]"):
        open_sequence(tmp_path)
    csv.write_text("\n".join([lines[0], lines[1], lines[2].replace(",", ",x", 1), *lines[3:]]) + "\n")
    with pytest.raises(DataError, match=r"camera_poses\.csv line 3"):
        open_sequence(tmp_path)
    (tmp_path / "calib" / "P_camera.txt").write_text("1 0 0 0\n0 1 0\n0 0 1 0\n")
    with pytest.raises(
        DataError, match=r"P_camera\.txt line 2: expected 4 numbers like the first row, got 3"
    ):
        open_sequence(tmp_path)


def test_short_sequence_unknown_options_and_layouts(tmp_path):
    write_folder(tmp_path, count=6)
    with pytest.raises(
        DataError, match=re.escape("has 6 frames but a window of 10 frames with step 1 needs 10")
    ):
        windows(tmp_path)
    with pytest.raises(DataError, match="window of 3 frames with step 3 needs 7"):
        windows(open_sequence(tmp_path), window=3, step=3)
    with pytest.raises(ConfigError, match=r"unknown option\(s\) \['fsp'\] for layout 'folder'"):
        open_sequence(tmp_path, fsp=10)
    with pytest.raises(ConfigError, match="unknown sequence layout 'kiti'"):
        open_sequence(tmp_path, layout="kiti")
    with pytest.raises(ConfigError, match="resize must be"):
        list(windows(tmp_path, window=3, resize="big"))
    with pytest.raises(ConfigError, match="mode must be one of"):
        windows(tmp_path, window=3, resize=(8, 8), mode="stretch")


def test_datamodule_fails_fast_in_setup_naming_split_and_spec(tmp_path):
    write_folder(tmp_path / "good", count=8)
    write_folder(tmp_path / "short", count=3)
    module = VideoWindowDataModule(train=[tmp_path / "good", tmp_path / "short"], window=4, num_workers=2)
    with pytest.raises(DataError, match=r"train sequence 1 \(.*short\): sequence 'short' has 3 frames"):
        module.setup("fit")
    missing = VideoWindowDataModule(val=[tmp_path / "good", {"path": tmp_path / "gone"}], window=4)
    with pytest.raises(DataError, match=r"val sequence 1 .*gone does not exist"):
        missing.setup("validate")
    with pytest.raises(ConfigError, match="no train sequences"):
        VideoWindowDataModule(val=[tmp_path / "good"], window=4).train_dataloader()
