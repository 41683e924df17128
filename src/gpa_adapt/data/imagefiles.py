"""Sequences stored as one image file per frame (used by the folder, KITTI and Boreas layouts).

Frame sizes are checked without decoding every image: the first frame is decoded when the
sequence is opened, and with ``check="headers"`` (the default) the PNG/JPEG headers and the last
bytes of all other files are read (a few bytes each) so that an empty file, a file that is not an
image, a frame of a different size or a truncated file (a PNG without its final ``IEND`` chunk, a
JPEG without its end-of-image marker, confirmed by decoding that one frame) fails at open time,
naming the file and the frame. ``check="lazy"`` skips that pass for very large folders (each frame
is then checked when it is decoded, still naming file and frame); ``check="full"`` decodes every
frame up front.

How pixels are read (:func:`read_rgb`): every frame becomes 8-bit RGB. Greyscale frames are
replicated to three channels, an alpha channel is dropped (not composited), 16-bit frames are scaled
to 8 bits (``round(v / 257)``, so 65535 becomes 255) and palette PNGs are expanded. The stored pixel
layout is used as it is: a JPEG's EXIF orientation tag is ignored, so that frames, their header
sizes and the calibration agree.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Sequence as SequenceABC
from pathlib import Path

import cv2
import numpy as np
import torch

from gpa_adapt.errors import ConfigError, DataError

__all__ = [
    "CHECK_MODES",
    "IMAGE_SUFFIXES",
    "ImageFileSequence",
    "has_complete_tail",
    "image_size_from_header",
    "list_images",
    "natural_key",
    "read_rgb",
    "to_tensor",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
CHECK_MODES = ("headers", "lazy", "full")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"
_JPEG_END = b"\xff\xd9"
_DECODE_FLAGS = cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH | cv2.IMREAD_IGNORE_ORIENTATION
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def natural_key(name: str) -> list[int | str]:
    """Sort key that orders ``frame2.png`` before ``frame10.png``."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def list_images(folder: Path) -> list[Path]:
    """``*.png|*.jpg|*.jpeg`` files (any case) directly in ``folder``, naturally sorted."""
    if not folder.is_dir():
        raise DataError(f"image folder {folder} does not exist or is not a folder")
    files = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()]
    return sorted(files, key=lambda p: natural_key(p.name))


def _jpeg_size(handle) -> tuple[int, int] | None:
    if handle.read(2) != b"\xff\xd8":
        return None
    while True:
        byte = handle.read(1)
        while byte and byte != b"\xff":
            byte = handle.read(1)
        while byte == b"\xff":
            byte = handle.read(1)
        if not byte:
            return None
        marker = byte[0]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            continue
        length_bytes = handle.read(2)
        if len(length_bytes) < 2:
            return None
        length = struct.unpack(">H", length_bytes)[0]
        if marker in _JPEG_SOF:
            data = handle.read(5)
            if len(data) < 5:
                return None
            height, width = struct.unpack(">HH", data[1:5])
            return height, width
        handle.seek(length - 2, 1)


def image_size_from_header(path: Path) -> tuple[int, int] | None:
    """``(H, W)`` read from a PNG or JPEG header without decoding; None if the header is not valid."""
    try:
        with open(path, "rb") as handle:
            head = handle.read(24)
            if head[:8] == _PNG_SIGNATURE and head[12:16] == b"IHDR":
                width, height = struct.unpack(">II", head[16:24])
                return height, width
            handle.seek(0)
            return _jpeg_size(handle)
    except OSError as err:
        raise DataError(f"cannot read image {path}: {err}") from err


def _frame_label(path: Path, frame: int | None) -> str:
    return f"image {path}" if frame is None else f"image {path} (frame {frame})"


def has_complete_tail(path: Path) -> bool:
    """False when a PNG lacks its final ``IEND`` chunk or a JPEG its end-of-image marker (reads the
    last bytes only; a JPEG with data appended after the marker also says False)."""
    try:
        with open(path, "rb") as handle:
            head = handle.read(8)
            handle.seek(max(0, path.stat().st_size - 64))
            tail = handle.read().rstrip(b"\x00")
    except OSError as err:
        raise DataError(f"cannot read image {path}: {err}") from err
    if head.startswith(_PNG_SIGNATURE):
        return tail.endswith(_PNG_END)
    return tail.endswith(_JPEG_END)


def read_rgb(path: Path, expected_hw: tuple[int, int] | None = None, frame: int | None = None) -> np.ndarray:
    """Decode ``path`` to ``(H, W, 3)`` uint8 RGB (see the module docstring for greyscale, alpha and
    16-bit frames); DataError names the file and, when given, the ``frame`` index."""
    label = _frame_label(path, frame)
    try:
        buffer = np.fromfile(path, dtype=np.uint8)
    except OSError as err:
        raise DataError(f"cannot read {label}: {err}") from err
    if buffer.size == 0:
        raise DataError(f"{label} is empty (0 bytes)")
    image = cv2.imdecode(buffer, _DECODE_FLAGS)
    if image is None:
        raise DataError(f"cannot decode {label}: the file is truncated, corrupt or not a PNG/JPEG image")
    if expected_hw is not None and image.shape[:2] != tuple(expected_hw):
        raise DataError(
            f"{label} is {image.shape[1]}x{image.shape[0]} (WxH) but the sequence's frames are "
            f"{expected_hw[1]}x{expected_hw[0]}; all frames of a sequence must have the same size"
        )
    if image.dtype == np.uint16:
        image = ((image.astype(np.uint32) + 128) // 257).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise DataError(f"{label} has {image.dtype} pixels; expected 8- or 16-bit PNG/JPEG frames")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def to_tensor(image: np.ndarray) -> torch.Tensor:
    """``(H, W, 3)`` uint8 -> ``(3, H, W)`` float32 in ``[0, 1]``."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0)


class ImageFileSequence:
    """Frames from a list of image files with known intrinsics, timestamps and optional GT poses.

    Args:
        files: one image per frame, in frame order.
        K: ``(3, 3)`` intrinsics of the images as stored.
        timestamps: ``(N,)`` float64 seconds (validated by the caller).
        gt_poses: ``(N, 4, 4)`` float64 camera-to-world poses or None.
        name: a short label used in logs and outputs.
        check: ``"headers"``, ``"lazy"`` or ``"full"`` (see the module docstring).
    """

    def __init__(
        self,
        files: SequenceABC[Path],
        K: torch.Tensor,
        timestamps: torch.Tensor,
        gt_poses: torch.Tensor | None,
        name: str,
        check: str = "headers",
    ) -> None:
        if check not in CHECK_MODES:
            raise ConfigError(f"check must be one of {CHECK_MODES}, got {check!r}")
        if not files:
            raise DataError(f"sequence {name!r} has no frames")
        self.files = [Path(p) for p in files]
        self.name = name
        self.K = K
        self.timestamps = timestamps
        self.gt_poses = gt_poses
        first = read_rgb(self.files[0], frame=0)
        self.image_size: tuple[int, int] = (int(first.shape[0]), int(first.shape[1]))
        """``(H, W)`` of every frame (from the first one)."""
        if check == "headers":
            self._check_headers()
        elif check == "full":
            for index, path in enumerate(self.files[1:], start=1):
                read_rgb(path, self.image_size, frame=index)

    def _check_headers(self) -> None:
        for index, path in enumerate(self.files[1:], start=1):
            label = _frame_label(path, index)
            try:
                empty = path.stat().st_size == 0
            except OSError as err:
                raise DataError(f"cannot read {label}: {err}") from err
            if empty:
                raise DataError(f"{label} is empty (0 bytes)")
            size = image_size_from_header(path)
            if size is None:
                raise DataError(f"{label} has no valid PNG/JPEG header (corrupt or not an image)")
            if size != self.image_size:
                raise DataError(
                    f"{label} is {size[1]}x{size[0]} (WxH) but {self.files[0].name} is "
                    f"{self.image_size[1]}x{self.image_size[0]}; all frames of a sequence must have "
                    "the same size"
                )
            if not has_complete_tail(path):
                read_rgb(path, self.image_size, frame=index)  # truncated or data appended: decode to tell

    def __len__(self) -> int:
        return len(self.files)

    def __repr__(self) -> str:
        h, w = self.image_size
        return f"{type(self).__name__}(name={self.name!r}, frames={len(self)}, size={w}x{h})"

    def _index(self, index: int) -> int:
        count = len(self.files)
        if not -count <= index < count:
            raise IndexError(f"frame {index} out of range for sequence {self.name!r} with {count} frames")
        return index % count

    def frame_array(self, index: int) -> np.ndarray:
        """Frame ``index`` as ``(H, W, 3)`` uint8 RGB."""
        index = self._index(index)
        return read_rgb(self.files[index], self.image_size, frame=index)

    def frame(self, index: int) -> torch.Tensor:
        """Frame ``index`` as ``(3, H, W)`` float32 RGB in ``[0, 1]``."""
        return to_tensor(self.frame_array(index))
