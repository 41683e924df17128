"""Ground-truth depth of a sequence's frames: rendered (synthetic) or KITTI's annotated depth maps.

A sequence with ground-truth depth has a ``gt_depth(index)`` method returning metric z-depth ``(H, W)``
float32 at the size of ``frame(index)`` (0 = no measurement), or None for a frame without ground
truth; :func:`depth_reader` gives that method or None. The synthetic streets return their exact
rendered depth (0 on sky).

KITTI's annotated depth (the depth-completion benchmark's ``data_depth_annotated``) is one 16-bit PNG
per frame: metres = value / 256, 0 = no measurement, named like the raw frame it belongs to
(``0000000005.png``; the first and last five frames of a drive have none). An image-folder sequence
(including a KITTI raw ``<drive>/image_02/data`` folder) finds them beside its frames at
``<drive>/proj_depth/groundtruth/image_02`` (the layout of the annotated archive merged into the raw
one), or takes ``depth=FOLDER``: a folder of such PNGs, or a drive folder holding
``proj_depth/groundtruth/<camera>``. Frames are matched to depth files by file name.

Ground truth is compared at the resolution the network saw, resampled by nearest neighbour
(:meth:`gpa_adapt.data.GeometryPlan.apply_depth`), never interpolated across holes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from gpa_adapt.errors import DataError

__all__ = [
    "KITTI_DEPTH_SCALE",
    "DepthFiles",
    "depth_files_for",
    "depth_reader",
    "find_kitti_depth_folder",
    "folder_depth",
    "read_kitti_depth_png",
    "resolve_depth_folder",
]

KITTI_DEPTH_SCALE = 256.0
"""KITTI annotated depth PNGs store ``metres * 256`` as uint16; 0 means no measurement."""

GROUNDTRUTH_SUBDIR = Path("proj_depth") / "groundtruth"


def read_kitti_depth_png(path: str | Path) -> np.ndarray:
    """Metric depth ``(H, W)`` float32 of a KITTI annotated depth PNG (value / 256; 0 = none)."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DataError(f"cannot read depth map {path}: the file is missing, empty or not an image")
    if image.dtype != np.uint16 or image.ndim != 2:
        kind = f"{image.dtype} with {1 if image.ndim == 2 else image.shape[2]} channel(s)"
        raise DataError(
            f"depth map {path} is {kind}; KITTI annotated depth is a single-channel 16-bit PNG (metres x 256)"
        )
    return image.astype(np.float32) / KITTI_DEPTH_SCALE


class DepthFiles:
    """Per-frame depth PNGs (``files[i]`` or None for a frame without ground truth), read on demand.

    Calling it with a frame index returns ``(H, W)`` float32 metres (a tensor) or None; a map whose
    size differs from ``image_hw`` is a :class:`DataError` naming the file.
    """

    def __init__(self, files: Sequence[Path | None], image_hw: tuple[int, int], folder: Path) -> None:
        self.files = list(files)
        self.image_hw = (int(image_hw[0]), int(image_hw[1]))
        self.folder = folder

    def __len__(self) -> int:
        return len(self.files)

    def __repr__(self) -> str:
        found = sum(f is not None for f in self.files)
        return f"DepthFiles({self.folder}, {found} of {len(self.files)} frames)"

    def __call__(self, index: int) -> torch.Tensor | None:
        path = self.files[index]
        if path is None:
            return None
        depth = read_kitti_depth_png(path)
        if depth.shape != self.image_hw:
            h, w = self.image_hw
            raise DataError(
                f"depth map {path} is {depth.shape[1]}x{depth.shape[0]} but its frame is {w}x{h}"
                " (WxH); ground-truth depth must have the size of the frames it belongs to"
            )
        return torch.from_numpy(depth)


def depth_files_for(frames: Sequence[Path], folder: Path, image_hw: tuple[int, int]) -> DepthFiles:
    """Match ``frames`` to the ``.png`` files of ``folder`` by file stem; at least one must match."""
    if not folder.is_dir():
        raise DataError(f"depth folder {folder} does not exist or is not a folder")
    available = {p.stem: p for p in folder.iterdir() if p.suffix.lower() == ".png" and p.is_file()}
    files = [available.get(Path(frame).stem) for frame in frames]
    if not any(files):
        example = Path(frames[0]).stem if frames else "?"
        found = ", ".join(sorted(available)[:3]) or "no .png files"
        raise DataError(
            f"depth folder {folder} has no map named like the frames (e.g. {example}.png; found {found})"
        )
    return DepthFiles(files, image_hw, folder)


def find_kitti_depth_folder(frames_dir: Path) -> Path | None:
    """``<drive>/proj_depth/groundtruth/<camera>`` beside a frames folder, or None.

    ``frames_dir`` is a KITTI raw ``<drive>/image_02/data`` folder or ``<drive>/image_02``.
    """
    candidates = []
    if frames_dir.name == "data":
        candidates.append(frames_dir.parent.parent / GROUNDTRUTH_SUBDIR / frames_dir.parent.name)
    candidates.append(frames_dir.parent / GROUNDTRUTH_SUBDIR / frames_dir.name)
    return next((c for c in candidates if c.is_dir()), None)


def resolve_depth_folder(depth: str | Path, camera: str, where: str) -> Path:
    """The folder of depth PNGs named by a ``depth=`` option: itself, or ``proj_depth/groundtruth/<camera>``
    inside a drive folder."""
    folder = Path(depth).expanduser()
    if not folder.is_dir():
        raise DataError(f"{where}: depth={depth} is not a folder of depth PNGs")
    inner = folder / GROUNDTRUTH_SUBDIR / camera
    if not any(p.suffix.lower() == ".png" for p in folder.iterdir()) and inner.is_dir():
        return inner
    return folder


def folder_depth(
    frames: Sequence[Path], frames_dir: Path, image_hw: tuple[int, int], depth: str | Path | None, where: str
) -> DepthFiles | None:
    """Depth of an image-folder sequence: the ``depth=`` folder, else the KITTI folder beside, else None."""
    camera = frames_dir.parent.name if frames_dir.name == "data" else frames_dir.name
    if depth is not None:
        folder = resolve_depth_folder(depth, camera, where)
    else:
        folder = find_kitti_depth_folder(frames_dir)
        if folder is None:
            return None
    return depth_files_for(frames, folder, image_hw)


def depth_reader(sequence: Any) -> Callable[[int], torch.Tensor | None] | None:
    """The sequence's ``gt_depth(index)`` (see the module docstring), or None when it has no depth."""
    reader = getattr(sequence, "gt_depth", None)
    return reader if callable(reader) else None
