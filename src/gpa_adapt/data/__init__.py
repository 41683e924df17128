"""Reading driving video: one :class:`FrameSequence` abstraction over many layouts, and windows of it.

``open_sequence(path)`` detects the layout (KITTI Odometry, Boreas, Brno Urban, a video file, a
generic image folder, or the in-memory synthetic streets of :mod:`gpa_adapt.synth`) and returns a
sequence with ``len()``, ``frame(i)``, ``K``, ``timestamps``, ``gt_poses`` and ``name``. Cameras with
lens distortion (radtan or fisheye, :mod:`gpa_adapt.data.distortion`) are undistorted on read, so ``K``
is always the pinhole K of the frames ``frame(i)`` returns. Ground-truth depth, where a sequence has
it (rendered, or KITTI's annotated depth maps), comes from ``gt_depth(i)`` (:mod:`.gt_depth`).
:func:`windows` cuts ordered windows for inference and :class:`VideoWindowDataModule` serves random
training windows and ordered validation/prediction windows to Lightning. New layouts are one class
decorated with :func:`register_layout`. The data module (and Lightning) is imported on first use.
"""

from __future__ import annotations

import importlib
from typing import Any

from gpa_adapt.data import boreas, brno, folder, kitti, synth, video  # noqa: F401  (register the layouts)
from gpa_adapt.data.distortion import LensDistortion, parse_distortion
from gpa_adapt.data.gt_depth import KITTI_DEPTH_SCALE, DepthFiles, depth_reader, read_kitti_depth_png
from gpa_adapt.data.imagefiles import ImageFileSequence
from gpa_adapt.data.sequence import (
    ArrayFrameSequence,
    FrameSequence,
    SequenceSpec,
    detect_layout,
    list_layouts,
    open_sequence,
    parse_spec,
    register_layout,
    truncate,
)
from gpa_adapt.data.transforms import (
    KEEP_ASPECT,
    GeometryPlan,
    WindowAugment,
    flip_window,
    plan_geometry,
    resize_depth_nearest,
)
from gpa_adapt.data.undistort import UndistortedSequence, undistort_sequence
from gpa_adapt.data.video import VideoSequence
from gpa_adapt.data.windows import WindowReader, check_window_fits, window_span, window_starts, windows

_DATAMODULE_NAMES = ("RandomWindowSampler", "VideoWindowDataModule", "WindowDataset", "collate_windows")

__all__ = [
    *_DATAMODULE_NAMES,
    "KEEP_ASPECT",
    "KITTI_DEPTH_SCALE",
    "ArrayFrameSequence",
    "DepthFiles",
    "FrameSequence",
    "GeometryPlan",
    "ImageFileSequence",
    "LensDistortion",
    "SequenceSpec",
    "UndistortedSequence",
    "VideoSequence",
    "WindowAugment",
    "WindowReader",
    "check_window_fits",
    "depth_reader",
    "detect_layout",
    "flip_window",
    "list_layouts",
    "open_sequence",
    "parse_distortion",
    "parse_spec",
    "plan_geometry",
    "read_kitti_depth_png",
    "register_layout",
    "resize_depth_nearest",
    "truncate",
    "undistort_sequence",
    "window_span",
    "window_starts",
    "windows",
]

_LAZY = {name: "gpa_adapt.data.datamodule" for name in _DATAMODULE_NAMES}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'gpa_adapt.data' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
