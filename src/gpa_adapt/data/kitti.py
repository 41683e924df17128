"""KITTI Odometry: ``dataset/sequences/XX/{image_0..3, calib.txt, times.txt}`` + ``dataset/poses/XX.txt``.

``path`` is a sequence folder (``.../sequences/07``) or the dataset root together with
``sequence="07"``. ``camera=`` picks ``image_<camera>`` (default ``2``, the left colour camera, when
present) and the matching projection matrix ``P<camera>`` of ``calib.txt`` gives ``K = P[:, :3]``.

Ground truth is read from ``<root>/poses/XX.txt`` (``root`` = the folder above ``sequences``) or a
``poses.txt`` inside the sequence folder. KITTI GT is the pose of the grey camera cam0; by default it is
returned unchanged (what the official evaluation compares against). ``lever_arm=True`` moves it to
the camera actually read, using the baseline in ``P<camera>[:, 3]`` (about 6 cm for image_2).

Small variant (e.g. the ``kitti-06-clip`` folder): ``image_l`` / ``image_r`` folders (left/right grey
cameras, so ``P0`` / ``P1``), a ``calib.txt`` whose 12-number lines carry no ``P0:`` labels (named
``P0``, ``P1``, ... in order), ``poses.txt`` next to it and no ``times.txt``: timestamps then step by
``1 / fps`` with ``fps=10`` (KITTI's rate).

Ground-truth depth (optional): ``depth=FOLDER`` of KITTI annotated 16-bit depth PNGs named like the
frames, or ``proj_depth/groundtruth/image_<camera>`` inside the sequence folder
(:mod:`gpa_adapt.data.gt_depth`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from gpa_adapt.data.calibration import as_intrinsics, read_projection_lines
from gpa_adapt.data.folder import read_poses
from gpa_adapt.data.frame_meta import check_timestamps, read_times_file
from gpa_adapt.data.frame_meta import timestamps_from_fps as _fps_times
from gpa_adapt.data.gt_depth import folder_depth
from gpa_adapt.data.imagefiles import ImageFileSequence, list_images
from gpa_adapt.data.sequence import register_layout
from gpa_adapt.errors import ConfigError, DataError

__all__ = ["KittiLayout"]

_CAMERA_PREFERENCE = ("2", "0", "3", "1", "l", "r")
_LETTER_CAMERAS = {"l": 0, "r": 1}


def _camera_folders(seq_dir: Path) -> dict[str, Path]:
    return {p.name[len("image_") :]: p for p in seq_dir.glob("image_*") if p.is_dir()}


def _projection_label(camera: str) -> str:
    if camera in _LETTER_CAMERAS:
        return f"P{_LETTER_CAMERAS[camera]}"
    return f"P{camera}"


@register_layout("kitti", priority=10)
class KittiLayout:
    """KITTI Odometry sequences (see the module docstring)."""

    @classmethod
    def detect(cls, path: Path) -> bool:
        if not path.is_dir():
            return False
        if (path / "sequences").is_dir():
            return True
        in_sequences = path.parent.name == "sequences"
        return ((path / "calib.txt").is_file() or in_sequences) and bool(_camera_folders(path))

    @classmethod
    def open(
        cls,
        path: Path,
        *,
        sequence: str | int | None = None,
        camera: str | int | None = None,
        K: Any = None,
        fps: float = 10.0,
        poses: str | Path | None = None,
        lever_arm: bool = False,
        check: str = "headers",
        name: str | None = None,
        depth: str | Path | None = None,
    ) -> ImageFileSequence:
        seq_dir = cls._sequence_folder(path, sequence)
        cameras = _camera_folders(seq_dir)
        if not cameras:
            raise DataError(f"KITTI sequence {seq_dir} has no image_* folders")
        camera = cls._pick_camera(seq_dir, cameras, camera)
        files = list_images(cameras[camera])
        if not files:
            raise DataError(f"KITTI image folder {cameras[camera]} contains no frames")
        calib_path = seq_dir / "calib.txt"
        label = _projection_label(camera)
        projection = None
        if K is None or lever_arm:
            if not calib_path.is_file():
                raise DataError(f"KITTI sequence {seq_dir} has no calib.txt (needed for K of image_{camera})")
            matrices = read_projection_lines(calib_path)
            if label not in matrices:
                raise DataError(
                    f"{calib_path} has no {label} line for image_{camera}; found {sorted(matrices)}"
                )
            projection = matrices[label]
        K_tensor = as_intrinsics(K if K is not None else projection, f"KITTI {seq_dir} K")
        times_path = seq_dir / "times.txt"
        if times_path.is_file():
            timestamps = check_timestamps(
                read_times_file(times_path), len(files), f"timestamps file {times_path}"
            )
        else:
            timestamps = check_timestamps(_fps_times(len(files), fps), len(files), f"{seq_dir} (fps={fps})")
        gt_poses = cls._ground_truth(seq_dir, poses, len(files))
        if gt_poses is not None and lever_arm and projection is not None:
            gt_poses = gt_poses @ _camera_offset(projection)
        prefix = "kitti-" if seq_dir.parent.name == "sequences" else ""
        label_name = name or f"{prefix}{seq_dir.name}-image_{camera}"
        sequence = ImageFileSequence(files, K_tensor, timestamps, gt_poses, label_name, check)
        gt_depth = folder_depth(files, cameras[camera], sequence.image_size, depth, f"KITTI {seq_dir}")
        if gt_depth is not None:
            sequence.gt_depth = gt_depth
        return sequence

    @staticmethod
    def _sequence_folder(path: Path, sequence: str | int | None) -> Path:
        if (path / "sequences").is_dir() and not (path / "calib.txt").is_file():
            available = sorted(p.name for p in (path / "sequences").iterdir() if p.is_dir())
            if sequence is None:
                raise ConfigError(f"KITTI root {path} needs sequence= one of {available}")
            seq_name = f"{int(sequence):02d}" if str(sequence).isdigit() else str(sequence)
            seq_dir = path / "sequences" / seq_name
            if not seq_dir.is_dir():
                raise DataError(f"KITTI sequence folder {seq_dir} does not exist; available: {available}")
            return seq_dir
        if sequence is not None:
            raise ConfigError(f"sequence={sequence!r} given but {path} is already a sequence folder")
        return path

    @staticmethod
    def _pick_camera(seq_dir: Path, cameras: dict[str, Path], camera: str | int | None) -> str:
        if camera is not None:
            camera = str(camera)
            if camera not in cameras:
                raise DataError(
                    f"KITTI sequence {seq_dir} has no image_{camera} folder; found {sorted(cameras)}"
                )
            return camera
        for candidate in _CAMERA_PREFERENCE:
            if candidate in cameras:
                return candidate
        return sorted(cameras)[0]

    @staticmethod
    def _ground_truth(seq_dir: Path, poses: str | Path | None, count: int) -> torch.Tensor | None:
        if poses is not None:
            return read_poses(Path(poses), count)[0]
        candidates = [seq_dir / "poses.txt"]
        if seq_dir.parent.name == "sequences":
            candidates.insert(0, seq_dir.parent.parent / "poses" / f"{seq_dir.name}.txt")
        for candidate in candidates:
            if candidate.is_file():
                return read_poses(candidate, count)[0]
        return None


def _camera_offset(projection: np.ndarray) -> torch.Tensor:
    """Pose of a rectified camera in cam0's frame from its ``P = K [I | t]``: centre at ``-t``."""
    t = np.linalg.solve(projection[:, :3], projection[:, 3])
    offset = np.eye(4)
    offset[:3, 3] = -t
    return torch.from_numpy(offset)
