"""Frames as they come: each kind of odd or broken frame is read correctly or refused at open,
naming the file and the frame (folder sequences and videos)."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest

from gpa_adapt.data import open_sequence
from gpa_adapt.errors import DataError
from test_data_support import textures, write_folder, write_image, write_video

K = [30.0, 28.0, 15.3, 11.6]


def _cut(path, keep: float) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_truncated_frame_is_refused_at_open_naming_file_and_frame(tmp_path, suffix):
    write_folder(tmp_path, count=6, names="frame{}" + suffix)
    _cut(tmp_path / f"frame4{suffix}", 0.6)  # header intact, pixels and end marker cut off
    with pytest.raises(DataError, match=rf"frame4\{suffix} \(frame 4\).*truncated"):
        open_sequence(tmp_path)
    lazy = open_sequence(tmp_path, check="lazy")  # the same error when that frame is read
    lazy.frame(3)
    with pytest.raises(DataError, match=rf"frame4\{suffix} \(frame 4\)"):
        lazy.frame(4)


def test_a_jpeg_with_data_after_its_end_marker_still_opens(tmp_path):
    frames = write_folder(tmp_path, count=4, names="frame{}.jpg")
    with open(tmp_path / "frame2.jpg", "ab") as handle:
        handle.write(b"trailing camera metadata")  # the tail check falls back to decoding
    seq = open_sequence(tmp_path)
    assert np.abs(seq.frame_array(2).astype(int) - frames[2].astype(int)).mean() < 8  # JPEG loss only


def test_zero_byte_frames_are_refused_at_open(tmp_path):
    write_folder(tmp_path, count=5)
    (tmp_path / "frame3.png").write_bytes(b"")
    with pytest.raises(DataError, match=r"frame3\.png \(frame 3\) is empty \(0 bytes\)"):
        open_sequence(tmp_path)
    (tmp_path / "frame3.png").unlink()
    (tmp_path / "frame0.png").write_bytes(b"")
    with pytest.raises(DataError, match=r"frame0\.png \(frame 0\) is empty \(0 bytes\)"):
        open_sequence(tmp_path)


def test_rgba_grey_and_16_bit_frames_are_read_as_8_bit_rgb(tmp_path):
    frames = write_folder(tmp_path, count=4)
    bgr = cv2.cvtColor(frames[1], cv2.COLOR_RGB2BGR)
    alpha = np.linspace(0, 255, bgr.shape[0] * bgr.shape[1]).reshape(bgr.shape[:2]).astype(np.uint8)
    assert cv2.imwrite(str(tmp_path / "frame1.png"), np.dstack([bgr, alpha]))  # RGBA: alpha dropped
    grey = frames[2][..., 1]
    write_image(tmp_path / "frame2.png", grey)  # greyscale: replicated
    deep = (np.arange(frames[3].size).reshape(frames[3].shape) * 37 % 65536).astype(np.uint16)
    assert cv2.imwrite(str(tmp_path / "frame3.png"), cv2.cvtColor(deep, cv2.COLOR_RGB2BGR))  # 16-bit
    seq = open_sequence(tmp_path)
    assert np.array_equal(seq.frame_array(1), frames[1])
    assert np.array_equal(seq.frame_array(2), np.repeat(grey[..., None], 3, axis=2))
    expected = np.round(deep / 257.0).astype(np.uint8)  # 65535 -> 255, the full range kept
    assert np.array_equal(seq.frame_array(3), expected)
    assert seq.frame(3).dtype.is_floating_point and float(seq.frame(3).max()) <= 1.0


def test_a_frame_of_another_size_is_refused_at_open_with_its_index(tmp_path):
    write_folder(tmp_path, count=5)
    write_image(tmp_path / "frame2.png", textures(1, size=(24, 40))[0])
    with pytest.raises(DataError, match=r"frame2\.png \(frame 2\) is 40x24 \(WxH\) but frame0\.png is 32x24"):
        open_sequence(tmp_path)


def test_repeated_and_backward_timestamps_are_refused_naming_the_frame(tmp_path):
    write_folder(tmp_path, count=5)
    (tmp_path / "times.txt").write_text("0.0\n0.1\n0.1\n0.3\n0.4\n")
    with pytest.raises(
        DataError, match=r"times\.txt: timestamps are not strictly increasing: frame 2 has 0\.1"
    ):
        open_sequence(tmp_path)
    (tmp_path / "times.txt").write_text("0.0\n0.1\n0.2\n0.15\n0.4\n")
    with pytest.raises(DataError, match=r"frame 3 has 0\.15 after 0\.2 at frame 2"):
        open_sequence(tmp_path)


def test_empty_and_cut_videos(tmp_path):
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    with pytest.raises(DataError, match=r"video .*empty\.mp4 is empty \(0 bytes\)"):
        open_sequence(empty, K=K)
    cut = tmp_path / "cut.mp4"
    write_video(cut, textures(12, size=(32, 48)), fps=10)
    _cut(cut, 0.5)  # an mp4 cut in half loses its index (moov atom at the end)
    with pytest.raises(DataError, match=r"OpenCV cannot open video .*cut\.mp4 \(truncated"):
        open_sequence(cut, K=K)


def test_truncated_avi_is_read_up_to_the_frame_before_the_cut_with_a_warning(tmp_path, caplog):
    frames = textures(30, size=(32, 48))
    path = tmp_path / "cut.avi"
    write_video(path, frames, fps=10)
    _cut(path, 0.6)
    with caplog.at_level(logging.WARNING, logger="gpa_adapt"):
        seq = open_sequence(path, K=K)
    count = len(seq)
    assert 5 < count < 30
    assert any(f"declares 30 frames but only {count + 1} can be read" in r.getMessage()
               and "cut.avi" in r.getMessage() for r in caplog.records)  # fmt: skip
    errors = [np.abs(seq.frame_array(i).astype(int) - frames[i].astype(int)).mean() for i in range(count)]
    assert max(errors) < 12  # MJPEG loss only: the frame the cut went through (error > 20) is left out
    with pytest.raises(IndexError):
        seq.frame_array(count)
