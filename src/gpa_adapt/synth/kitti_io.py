"""Write a rendered sequence in the KITTI-odometry layout, and a minimal reader for round trips.

Layout under ``root``::

    sequences/SS/image_2/000000.png ...   8-bit RGB frames
    sequences/SS/proj_depth/groundtruth/image_2/000000.png ...
                                          ground-truth depth as KITTI annotates it: 16-bit, metres x 256
                                          (0 = sky or beyond 255.99 m), found by the KITTI loader
    sequences/SS/calib.txt                P0..P3 and Tr lines, 12 numbers each (K in P0 and P2)
    sequences/SS/times.txt                one timestamp [s] per frame
    poses/SS.txt                          12 numbers per frame: the top 3x4 of camera-to-world

The synthetic camera is both KITTI's cam0 (whose poses are given) and cam2 (whose images are written),
so P0 = P2 = [K | 0]; P1/P3 carry KITTI's 0.54 m stereo baseline for tools that expect it.
The full KITTI loader is :mod:`gpa_adapt.data`; :func:`read_kitti` exists to check what was written.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from gpa_adapt.data.gt_depth import KITTI_DEPTH_SCALE
from gpa_adapt.errors import DataError
from gpa_adapt.files import atomic_write_text, write_image

__all__ = ["read_kitti", "write_kitti"]

_BASELINE = 0.54
_MAX_DEPTH_STORED = 65535
DEPTH_FOLDER = Path("proj_depth") / "groundtruth" / "image_2"


def _row(matrix: np.ndarray) -> str:
    return " ".join(f"{value:.12e}" for value in np.asarray(matrix, dtype=np.float64).reshape(-1))


def write_kitti(seq: Any, root: str | Path, name: str = "00") -> Path:
    """Write ``seq`` (a :class:`~gpa_adapt.synth.sequence.SynthSequence`) under ``root``.

    Returns the sequence folder ``root/sequences/<name>``.

    Depth is written when the sequence has a ``depth`` attribute (KITTI's annotated-depth format, read
    back by ``open_sequence`` as the sequence's ground-truth depth); depth beyond 255.99 m becomes 0.
    """
    root = Path(root)
    folder = root / "sequences" / name
    (folder / "image_2").mkdir(parents=True, exist_ok=True)
    (root / "poses").mkdir(parents=True, exist_ok=True)
    K = np.asarray(torch.as_tensor(seq.K, dtype=torch.float64))
    P0 = np.concatenate([K, np.zeros((3, 1))], axis=1)
    P1 = P0.copy()
    P1[0, 3] = -K[0, 0] * _BASELINE
    tr = np.eye(4)[:3]
    calib = [f"P0: {_row(P0)}", f"P1: {_row(P1)}", f"P2: {_row(P0)}", f"P3: {_row(P1)}", f"Tr: {_row(tr)}"]
    atomic_write_text(folder / "calib.txt", "\n".join(calib) + "\n")
    times = np.asarray(torch.as_tensor(seq.timestamps, dtype=torch.float64))
    atomic_write_text(folder / "times.txt", "".join(f"{t:.6e}\n" for t in times))
    poses = seq.gt_poses
    if poses is not None:
        rows = np.asarray(torch.as_tensor(poses, dtype=torch.float64))[:, :3, :]
        atomic_write_text(root / "poses" / f"{name}.txt", "".join(_row(p) + "\n" for p in rows))
    depth = getattr(seq, "depth", None)
    if depth is not None:
        (folder / DEPTH_FOLDER).mkdir(parents=True, exist_ok=True)
    for i in range(len(seq)):
        rgb = (seq.frame(i).clamp(0, 1).permute(1, 2, 0).numpy() * 255.0).round().astype(np.uint8)
        write_image(folder / "image_2" / f"{i:06d}.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        if depth is not None:
            stored = np.round(np.asarray(depth[i], dtype=np.float64) * KITTI_DEPTH_SCALE)
            stored[(stored > _MAX_DEPTH_STORED) | (stored < 0)] = 0
            write_image(folder / DEPTH_FOLDER / f"{i:06d}.png", stored.astype(np.uint16))
    return folder


def _numbers(line: str, path: Path, lineno: int, count: int) -> np.ndarray:
    try:
        values = np.array([float(v) for v in line.split()], dtype=np.float64)
    except ValueError as error:
        raise DataError(f"{path}:{lineno}: expected {count} numbers, got {line.strip()!r}") from error
    if values.size != count:
        raise DataError(f"{path}:{lineno}: expected {count} numbers, got {values.size}")
    return values


def _read_image(path: Path, flags: int) -> np.ndarray:
    image = cv2.imread(str(path), flags)
    if image is None:
        raise DataError(f"cannot read image {path}")
    return image


def read_kitti(root: str | Path, name: str = "00") -> dict[str, Any]:
    """Read what :func:`write_kitti` wrote.

    Returns a dict with ``images`` (N, 3, H, W) float32 in [0, 1], ``depth`` (N, H, W) float32 metres
    (or None), ``poses`` (N, 4, 4) float64 camera-to-world (or None), ``K`` (3, 3) float64 from P2,
    ``calib`` (name -> (3, 4) float64) and ``timestamps`` (N,) float64.
    """
    root = Path(root)
    folder = root / "sequences" / name
    calib_path = folder / "calib.txt"
    if not calib_path.is_file():
        raise DataError(f"{calib_path} is missing (expected a KITTI-odometry sequence folder)")
    calib: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(calib_path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise DataError(f"{calib_path}:{lineno}: expected 'NAME: 12 numbers', got {line.strip()!r}")
        calib[key.strip()] = _numbers(rest, calib_path, lineno, 12).reshape(3, 4)
    if "P2" not in calib:
        raise DataError(f"{calib_path}: no P2 line (the colour camera's projection)")
    frames = sorted((folder / "image_2").glob("*.png"))
    if not frames:
        raise DataError(f"{folder / 'image_2'} holds no .png frames")
    images = np.stack([cv2.cvtColor(_read_image(p, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for p in frames])
    depth = None
    if (folder / DEPTH_FOLDER).is_dir():
        depth_frames = [folder / DEPTH_FOLDER / p.name for p in frames]
        stored = np.stack([_read_image(p, cv2.IMREAD_UNCHANGED) for p in depth_frames]).astype(np.float32)
        depth = stored / KITTI_DEPTH_SCALE
    times_path = folder / "times.txt"
    lines = [ln for ln in times_path.read_text().splitlines() if ln.strip()] if times_path.is_file() else []
    timestamps = np.array([_numbers(ln, times_path, i + 1, 1)[0] for i, ln in enumerate(lines)])
    if len(lines) and len(timestamps) != len(frames):
        raise DataError(f"{times_path}: {len(timestamps)} timestamps for {len(frames)} frames")
    poses = None
    pose_path = root / "poses" / f"{name}.txt"
    if pose_path.is_file():
        rows = [ln for ln in pose_path.read_text().splitlines() if ln.strip()]
        poses = np.tile(np.eye(4), (len(rows), 1, 1))
        for i, line in enumerate(rows):
            poses[i, :3, :] = _numbers(line, pose_path, i + 1, 12).reshape(3, 4)
    return {
        "images": torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0,
        "depth": None if depth is None else torch.from_numpy(depth),
        "poses": None if poses is None else torch.from_numpy(poses),
        "K": torch.from_numpy(calib["P2"][:, :3].copy()),
        "calib": calib,
        "timestamps": torch.from_numpy(timestamps),
    }
