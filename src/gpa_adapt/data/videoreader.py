"""Lazy, seekable decoding of one video file with OpenCV.

Opening a video checks that OpenCV can read it and indexes it: the frame count and rate come from the
container, and the last frame is decoded to confirm the count (when that fails the frames are
counted by grabbing them all, ``index="scan"`` forces this). An empty file, or one OpenCV cannot
open (an mp4 cut before its index, a codec it lacks), is a DataError naming the file; a truncated
video that still opens is read up to the last frame before the cut (the frame the file is cut in
decodes without an error but with made-up pixels, so it is left out), with a warning that names the
file, the frame count its container declares and the count that is read. The index is cached per file (path,
size, modification time) so that reopening the same video, e.g. in each data-loader worker, is
cheap. Frames are decoded on demand: consecutive reads continue the decoder, other reads seek, and
the most recent frames are kept in a small cache (64 MB by default) because overlapping windows
read them again. The OpenCV capture is not pickled; each process opens its own.

Seeking uses ``CAP_PROP_POS_FRAMES`` of OpenCV's FFmpeg backend, which seeks to the preceding key
frame and decodes forward; it is frame-exact for the mp4v/MJPG files of the tests. For codecs or
containers where it is not (some variable-frame-rate or B-frame streams), read the video sequentially
(ordered windows with a stride below the window length mostly continue the decoder) or extract the
frames to an image folder first.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gpa_adapt.errors import ConfigError, DataError

logger = logging.getLogger(__name__)

__all__ = ["VIDEO_SUFFIXES", "VideoIndex", "VideoReader"]

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv")
_INDEX_MODES = ("metadata", "scan")
_INDEX_CACHE: dict[tuple[str, int, int, str], VideoIndex] = {}


@dataclass(frozen=True)
class VideoIndex:
    """What opening a video learned: frame count, rate (frames per second) and frame size ``(H, W)``."""

    count: int
    fps: float
    height: int
    width: int


def _open_capture(path: Path) -> cv2.VideoCapture:
    if path.is_file() and path.stat().st_size == 0:
        raise DataError(f"video {path} is empty (0 bytes)")
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise DataError(
            f"OpenCV cannot open video {path} (truncated, an unsupported codec or not a video; "
            "an mp4 cut short loses the index it needs)"
        )
    return capture


def _build_index(path: Path, mode: str) -> VideoIndex:
    capture = _open_capture(path)
    try:
        ok, first = capture.read()
        if not ok or first is None:
            raise DataError(f"OpenCV opened video {path} but cannot decode its first frame")
        fps = float(capture.get(cv2.CAP_PROP_FPS))
        count = declared = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        if mode == "metadata" and count > 1:
            capture.set(cv2.CAP_PROP_POS_FRAMES, count - 1)
            ok, last = capture.read()
            if not ok or last is None:
                count = 0
        if mode == "scan" or count < 1:
            capture.set(cv2.CAP_PROP_POS_FRAMES, 0)
            count = 0
            while capture.grab():
                count += 1
    finally:
        capture.release()
    if 0 < count < declared:
        # a cut file: the last frame it still yields is the one the cut went through (a decoder
        # fills the missing part without an error), so only the frames before it are kept
        kept = count - 1
        logger.warning(
            "video %s: its container declares %d frames but only %d can be read (a truncated file?); "
            "reading the first %d, without the frame the file is cut in",
            path,
            declared,
            count,
            kept,
        )
        count = kept
    if count < 1:
        raise DataError(f"video {path} has no decodable frames (declared: {declared})")
    return VideoIndex(count=count, fps=fps, height=int(first.shape[0]), width=int(first.shape[1]))


def index_video(path: Path, mode: str = "metadata") -> VideoIndex:
    """Frame count, rate and size of ``path`` (cached per path, size and modification time)."""
    if mode not in _INDEX_MODES:
        raise ConfigError(f"index must be one of {_INDEX_MODES}, got {mode!r}")
    try:
        stat = path.stat()
    except OSError as err:
        raise DataError(f"video {path} does not exist or cannot be read: {err}") from err
    key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns, mode)
    if key not in _INDEX_CACHE:
        _INDEX_CACHE[key] = _build_index(path, mode)
    return _INDEX_CACHE[key]


class VideoReader:
    """Random access to the frames of one video as ``(H, W, 3)`` uint8 RGB arrays.

    Args:
        path: the video file.
        index: ``"metadata"`` (trust the container's count after checking the last frame) or
            ``"scan"`` (count by decoding every frame once).
        cache_bytes: budget for recently decoded frames.
    """

    def __init__(self, path: str | Path, index: str = "metadata", cache_bytes: int = 64 << 20) -> None:
        self.path = Path(path)
        self.info = index_video(self.path, index)
        frame_bytes = self.info.height * self.info.width * 3
        self._cache_frames = max(1, cache_bytes // max(frame_bytes, 1))
        self._capture: cv2.VideoCapture | None = None
        self._next = 0
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()

    def __len__(self) -> int:
        return self.info.count

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_capture"] = None
        state["_next"] = 0
        state["_cache"] = OrderedDict()
        return state

    def read(self, index: int) -> np.ndarray:
        """Decode frame ``index`` (0-based) of the video; DataError names the file and frame."""
        if not 0 <= index < self.info.count:
            raise IndexError(
                f"frame {index} out of range for video {self.path} with {self.info.count} frames"
            )
        cached = self._cache.get(index)
        if cached is not None:
            self._cache.move_to_end(index)
            return cached
        if self._capture is None:
            self._capture = _open_capture(self.path)
            self._next = 0
        if index != self._next:
            self._capture.set(cv2.CAP_PROP_POS_FRAMES, index)
        ok, image = self._capture.read()
        if not ok or image is None:
            self._capture.release()
            self._capture = None
            raise DataError(f"cannot decode frame {index} of video {self.path} (truncated or corrupt file)")
        self._next = index + 1
        if image.shape[:2] != (self.info.height, self.info.width):
            raise DataError(
                f"frame {index} of video {self.path} is {image.shape[1]}x{image.shape[0]}, expected "
                f"{self.info.width}x{self.info.height}"
            )
        rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        self._cache[index] = rgb
        if len(self._cache) > self._cache_frames:
            self._cache.popitem(last=False)
        return rgb

    def close(self) -> None:
        """Release the decoder (it reopens on the next read)."""
        if self._capture is not None:
            self._capture.release()
            self._capture = None
