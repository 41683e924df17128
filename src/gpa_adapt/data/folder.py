"""Generic image folder: ``*.png|*.jpg`` frames in natural order plus small side files.

Side files (all optional, looked up in the folder itself):

- intrinsics: ``intrinsics.yaml|.json`` (or ``calib.yaml``, ``camera.yaml``, ...) in the folder or its
  parent, with ``fx, fy, cx, cy`` or a 3x3 ``K`` and optionally lens distortion (``dist: [k1, k2, p1,
  p2, k3]`` or named ``k1, k2, ...`` keys, ``distortion_model: radtan | fisheye``); overridden by the
  ``K=``, ``intrinsics=`` or ``fov_deg=`` options, with ``dist=`` / ``dist_model=`` for the distortion.
  Distorted frames are undistorted on read (:mod:`gpa_adapt.data.distortion`): the sequence's ``K``
  is then the pinhole K of the undistorted frames.
- timestamps: ``times.txt`` (one value in seconds per line); else the ``fps=`` option; else the
  timestamps of a TUM poses file; else 10 Hz (KITTI's rate), logged.
- ground truth: ``poses.txt`` or ``groundtruth.txt`` in KITTI (12 numbers) or TUM format, or ``poses=``.
- ground-truth depth: KITTI annotated depth PNGs at ``<drive>/proj_depth/groundtruth/<camera>`` beside a
  KITTI raw ``<drive>/<camera>/data`` folder, or ``depth=FOLDER`` (:mod:`gpa_adapt.data.gt_depth`).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gpa_adapt.data.calibration import resolve_calibration
from gpa_adapt.data.frame_meta import check_poses, check_timestamps, read_times_file, timestamps_from_fps
from gpa_adapt.data.gt_depth import folder_depth
from gpa_adapt.data.imagefiles import IMAGE_SUFFIXES, ImageFileSequence, list_images, read_rgb
from gpa_adapt.data.sequence import register_layout
from gpa_adapt.data.undistort import UndistortedSequence, undistort_sequence
from gpa_adapt.errors import DataError
from gpa_adapt.trajectory_io import read_trajectory

__all__ = ["DEFAULT_FPS", "FolderLayout"]

DEFAULT_FPS = 10.0
"""Frame rate assumed when a folder has neither ``times.txt`` nor an ``fps=`` option."""
POSES_FILE_NAMES = ("poses.txt", "groundtruth.txt")
_log = logging.getLogger(__name__)


def read_poses(path: Path, count: int) -> tuple[torch.Tensor, np.ndarray | None]:
    """GT poses ``(N, 4, 4)`` float64 tensor and TUM timestamps (or None) from a trajectory file."""
    poses, stamps = read_trajectory(path)
    return check_poses(poses, count, f"poses file {path}"), stamps


def frame_timestamps(
    count: int, times_file: Path | None, fps: float | None, fallback: np.ndarray | None, where: str
) -> torch.Tensor:
    """Timestamps from ``times_file``, else ``fps``, else ``fallback`` (array or None), else 10 Hz."""
    if times_file is not None:
        return check_timestamps(read_times_file(times_file), count, f"timestamps file {times_file}")
    if fps is not None:
        return check_timestamps(timestamps_from_fps(count, fps), count, f"{where} (fps={fps})")
    if fallback is not None:
        return check_timestamps(fallback, count, f"{where} (timestamps of the poses file)")
    _log.info("%s has no times.txt and no fps option: assuming %.0f Hz", where, DEFAULT_FPS)
    return check_timestamps(timestamps_from_fps(count, DEFAULT_FPS), count, where)


@register_layout("folder", priority=-100)
class FolderLayout:
    """A folder of frames (see the module docstring for the side files)."""

    @classmethod
    def detect(cls, path: Path) -> bool:
        return path.is_dir() and any(p.suffix.lower() in IMAGE_SUFFIXES for p in path.iterdir())

    @classmethod
    def open(
        cls,
        path: Path,
        *,
        K: Any = None,
        intrinsics: str | Path | None = None,
        fov_deg: float | None = None,
        dist: Any = None,
        dist_model: str | None = None,
        fps: float | None = None,
        times: str | Path | None = None,
        poses: str | Path | None = None,
        check: str = "headers",
        name: str | None = None,
        depth: str | Path | None = None,
    ) -> ImageFileSequence | UndistortedSequence:
        files = list_images(path)
        if not files:
            raise DataError(f"image folder {path} contains no {'/'.join(IMAGE_SUFFIXES)} frames")
        where = f"image folder {path}"
        image_hw = read_rgb(files[0], frame=0).shape[:2]
        camera = resolve_calibration(
            K, intrinsics, fov_deg, [path, path.parent], image_hw, where, dist, dist_model
        )
        poses_path = Path(poses) if poses is not None else _first_file(path, POSES_FILE_NAMES)
        gt_poses, pose_stamps = (None, None)
        if poses_path is not None:
            gt_poses, pose_stamps = read_poses(poses_path, len(files))
        times_path = Path(times) if times is not None else _first_file(path, ("times.txt",))
        timestamps = frame_timestamps(len(files), times_path, fps, pose_stamps, where)
        gt_depth = folder_depth(files, path, image_hw, depth, where)
        sequence = ImageFileSequence(files, camera.K, timestamps, gt_poses, name or path.name, check)
        if gt_depth is not None:
            sequence.gt_depth = gt_depth
        return undistort_sequence(sequence, camera.distortion, where)


def _first_file(folder: Path, names: tuple[str, ...]) -> Path | None:
    for file_name in names:
        if (folder / file_name).is_file():
            return folder / file_name
    return None
