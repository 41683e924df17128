"""Brno Urban Dataset recording: ``camera_<name>/{video.mp4, timestamps.txt}``, ``calibrations/``.

``camera=`` picks the camera folder (``"camera_left_front"`` or just ``"left_front"``; default
``camera_left_front`` when present, else the first ``camera_*`` folder with a video). Each line of
``timestamps.txt`` is ``<system timestamp>, <image sequence number>, <internal camera timestamp>``;
the system timestamp becomes the frame time. Its unit is inferred from its size (seconds,
milliseconds, microseconds or nanoseconds since the epoch) unless ``time_unit="s"|"ms"|"us"|"ns"``.
There must be one line per decoded video frame.

Intrinsics come from ``K=`` or ``calibrations/<camera>.yaml`` (any of the forms accepted by
:func:`~gpa_adapt.data.calibration.as_intrinsics`, OpenCV FileStorage YAML included; the exact
schema of the published files was not available when this was written, so check K on your data).
The dataset has GNSS positions but no 6-DoF ground truth, so ``gt_poses`` is None.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from gpa_adapt.data.calibration import as_intrinsics, check_timestamps, read_intrinsics_file, read_times_file
from gpa_adapt.data.sequence import register_layout
from gpa_adapt.data.video import VideoSequence
from gpa_adapt.data.videoreader import VideoReader
from gpa_adapt.errors import ConfigError, DataError

__all__ = ["BrnoLayout", "timestamp_scale"]

_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}


def timestamp_scale(values: np.ndarray, unit: str | None) -> float:
    """Factor turning epoch timestamps in ``unit`` (or the unit inferred from their size) into seconds."""
    if unit is not None:
        if unit not in _UNITS:
            raise ConfigError(f"time_unit must be one of {sorted(_UNITS)}, got {unit!r}")
        return _UNITS[unit]
    magnitude = float(np.max(np.abs(values))) if values.size else 0.0
    if magnitude > 1e17:
        return 1e-9
    if magnitude > 1e14:
        return 1e-6
    if magnitude > 1e11:
        return 1e-3
    return 1.0


def _camera_folders(path: Path) -> list[Path]:
    return sorted(p for p in path.glob("camera_*") if (p / "video.mp4").is_file())


@register_layout("brno", priority=10)
class BrnoLayout:
    """Brno Urban recordings (see the module docstring)."""

    @classmethod
    def detect(cls, path: Path) -> bool:
        return path.is_dir() and bool(_camera_folders(path))

    @classmethod
    def open(
        cls,
        path: Path,
        *,
        camera: str | None = None,
        K: Any = None,
        time_unit: str | None = None,
        index: str = "metadata",
        name: str | None = None,
    ) -> VideoSequence:
        camera_dir = cls._camera_dir(path, camera)
        reader = VideoReader(camera_dir / "video.mp4", index=index)
        times_path = camera_dir / "timestamps.txt"
        raw = read_times_file(times_path)
        if raw.shape[0] != reader.info.count:
            raise DataError(
                f"{times_path} has {raw.shape[0]} lines but {camera_dir / 'video.mp4'} has "
                f"{reader.info.count} frames; expected one timestamp per frame (if the container's frame "
                "count is wrong, index='scan' counts the frames by decoding them)"
            )
        timestamps = check_timestamps(
            raw * timestamp_scale(raw, time_unit), raw.shape[0], f"timestamps file {times_path}"
        )
        if K is not None:
            K_tensor = as_intrinsics(K, f"Brno {path}: option K")
        else:
            calib = path / "calibrations" / f"{camera_dir.name}.yaml"
            if not calib.is_file():
                raise DataError(f"Brno recording {path} has no {calib.relative_to(path)} and no K= option")
            K_tensor, size = read_intrinsics_file(calib)
            if size is not None and size != (reader.info.height, reader.info.width):
                raise DataError(
                    f"{calib} is for {size[1]}x{size[0]} images but {camera_dir / 'video.mp4'} is "
                    f"{reader.info.width}x{reader.info.height}"
                )
        frames = np.arange(reader.info.count, dtype=np.int64)
        return VideoSequence(
            reader, frames, K_tensor, timestamps, None, name or f"{path.name}-{camera_dir.name}"
        )

    @staticmethod
    def _camera_dir(path: Path, camera: str | None) -> Path:
        cameras = _camera_folders(path)
        if camera is None:
            preferred = path / "camera_left_front"
            if preferred in cameras:
                return preferred
            if not cameras:
                raise DataError(f"Brno recording {path} has no camera_*/video.mp4")
            return cameras[0]
        folder = path / (camera if camera.startswith("camera_") else f"camera_{camera}")
        if folder not in cameras:
            raise DataError(
                f"Brno recording {path} has no {folder.name}/video.mp4; found {[c.name for c in cameras]}"
            )
        return folder
