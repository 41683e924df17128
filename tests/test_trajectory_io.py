"""Trajectory file reading and writing: round trips, format detection and bad-input errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gpa_adapt.errors import DataError
from gpa_adapt.geometry.se3 import make_se3, so3_exp
from gpa_adapt.trajectory_io import load_trajectory, read_trajectory, write_kitti, write_tum


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    gen = torch.Generator().manual_seed(seed)
    R = so3_exp(torch.randn(n, 3, generator=gen, dtype=torch.float64))
    t = torch.randn(n, 3, generator=gen, dtype=torch.float64) * 10
    return make_se3(R, t).numpy()


def test_kitti_round_trip(tmp_path):
    poses = random_poses(7)
    path = tmp_path / "est.txt"
    write_kitti(path, poses)
    assert all(len(line.split()) == 12 for line in path.read_text().splitlines())
    back, stamps = read_trajectory(path)
    assert stamps is None
    np.testing.assert_allclose(back, poses, atol=1e-12)


def test_tum_round_trip_and_quaternion_order(tmp_path):
    poses = random_poses(5, seed=1)
    stamps = 1.6e9 + np.arange(5) * 0.1
    path = tmp_path / "est_tum.txt"
    write_tum(path, stamps, torch.from_numpy(poses))
    back, back_stamps = read_trajectory(path)
    np.testing.assert_allclose(back, poses, atol=1e-12)
    np.testing.assert_allclose(back_stamps, stamps, atol=1e-6)
    # a 90 degree turn about z written by hand: qz = qw = sqrt(1/2) in "qx qy qz qw" order
    hand = tmp_path / "hand.txt"
    h = np.sqrt(0.5)
    hand.write_text(f"# t tx ty tz qx qy qz qw\n0.0 1 2 3 0 0 {h} {h}\n")
    (pose,), _ = read_trajectory(hand)
    np.testing.assert_allclose(pose[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(pose[:3, 3], [1, 2, 3])


def test_kitti_with_frame_index_column(tmp_path):
    poses = random_poses(3, seed=2)
    rows = poses[:, :3, :].reshape(3, 12)
    path = tmp_path / "indexed.txt"
    path.write_text("".join(f"{i * 2} " + " ".join(map(str, r.tolist())) + "\n" for i, r in enumerate(rows)))
    traj = load_trajectory(path)
    assert traj.fmt == "kitti"
    np.testing.assert_array_equal(traj.frame_ids, [0, 2, 4])
    np.testing.assert_allclose(traj.poses, poses, atol=1e-12)


def test_slightly_non_orthonormal_rotation_is_repaired(tmp_path):
    pose = random_poses(1, seed=3)[0]
    noisy = pose.copy()
    noisy[:3, :3] += 1e-5 * np.random.default_rng(0).standard_normal((3, 3))
    path = tmp_path / "f32.txt"
    path.write_text(" ".join(map(str, noisy[:3, :].reshape(-1).tolist())) + "\n")
    (back,), _ = read_trajectory(path)
    R = back[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(R, pose[:3, :3], atol=1e-4)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n", r"bad\.txt:2: 11 numbers"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 x 0 0 1 0\n", r"bad\.txt:2: not a number"),
        ("# header\n1 0 0 0 0 1 0 0 0 0 1 nan\n", r"bad\.txt:2: pose contains NaN"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 1 0 0 0 0 1 0\n", r"bad\.txt:2: rotation is not orthonormal"),
        ("-1 0 0 0 0 1 0 0 0 0 1 0\n", r"bad\.txt:1: rotation is not orthonormal.*det = -1"),
        ("1 2 3 4 5\n", r"bad\.txt:1: 5 numbers; expected 12 or 13"),
        ("0.0 0 0 0 0 0 0 1\n0.0 0 0 0 0 0 0 1\n", r"bad\.txt:2: timestamp 0\.0 does not increase"),
        ("0.0 0 0 0 0 0 0 2\n", r"bad\.txt:1: quaternion norm 2\.0"),
        ("\n# nothing\n", r"bad\.txt contains no poses"),
    ],
)
def test_malformed_files_name_the_line(tmp_path, text, match):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(DataError, match=match):
        read_trajectory(path)


def test_explicit_format_mismatch_and_missing_file(tmp_path):
    path = tmp_path / "k.txt"
    write_kitti(path, random_poses(2))
    with pytest.raises(DataError, match="do not fit the requested 'tum'"):
        read_trajectory(path, fmt="tum")
    with pytest.raises(DataError, match="does not exist"):
        read_trajectory(tmp_path / "missing.txt")


def test_failed_write_keeps_existing_file(tmp_path):
    path = tmp_path / "keep.txt"
    write_kitti(path, random_poses(2))
    before = path.read_text()
    bad = random_poses(3)
    bad[1, 0, 3] = np.nan
    with pytest.raises(DataError, match="pose 1 contains NaN"):
        write_kitti(path, bad)
    with pytest.raises(DataError, match="2 timestamps for 3 poses"):
        write_tum(path, [0.0, 1.0], random_poses(3))
    assert path.read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]
