"""The ``FrameSequence`` protocol, the layout registry, :func:`open_sequence` and :func:`truncate`.

A sequence is an ordered list of frames from one camera with fixed intrinsics: ``len(seq)`` frames,
``seq.frame(i)`` a ``(3, H, W)`` float RGB tensor in ``[0, 1]``, ``seq.K`` the ``(3, 3)`` intrinsics of
those frames, ``seq.timestamps`` ``(N,)`` float64 seconds, ``seq.gt_poses`` ``(N, 4, 4)`` float64
camera-to-world or None, and ``seq.name``. File-backed sequences may also offer the fast path of
:class:`ArrayFrameSequence`, and sequences with ground-truth depth a ``gt_depth(i)`` method
(:mod:`gpa_adapt.data.gt_depth`). Each on-disk layout is one small class registered with
:func:`register_layout`; :func:`open_sequence` picks the layout (detected or named) and opens it.
"""

from __future__ import annotations

import difflib
import inspect
import os
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np
import torch

from gpa_adapt.errors import ConfigError, DataError

__all__ = [
    "ArrayFrameSequence",
    "FrameSequence",
    "Layout",
    "SequenceSpec",
    "detect_layout",
    "list_layouts",
    "open_sequence",
    "parse_spec",
    "register_layout",
    "truncate",
]


@runtime_checkable
class FrameSequence(Protocol):
    """What every source of frames provides (see the module docstring for shapes and units)."""

    name: str
    """A short label for logs and output files."""

    def __len__(self) -> int: ...

    def frame(self, index: int) -> torch.Tensor: ...

    K: torch.Tensor
    """``(3, 3)`` float intrinsics of the frames as returned by ``frame()``."""
    timestamps: torch.Tensor
    """``(N,)`` float64 seconds, strictly increasing."""
    gt_poses: torch.Tensor | None
    """``(N, 4, 4)`` float64 camera-to-world ground truth, or None."""


@runtime_checkable
class ArrayFrameSequence(FrameSequence, Protocol):
    """A sequence that can also hand out raw frames, the fast path of window reading.

    ``frame_array(i)`` returns frame ``i`` as an ``(H, W, 3)`` uint8 RGB array (no float conversion), so
    resizing happens on 8-bit data; ``frame(i)`` must equal ``frame_array(i) / 255`` as a tensor.
    """

    def frame_array(self, index: int) -> np.ndarray: ...


SequenceSpec = str | os.PathLike | FrameSequence | Mapping[str, Any]
"""What :func:`open_sequence` and the data module accept: a path or ``layout:path?k=v`` string, a
sequence object (returned as is), or a mapping with ``path`` (or ``source``), optional ``layout`` and
the layout's options."""


class Layout(Protocol):
    """A registered layout class: ``detect(path)`` and ``open(path, **options)`` classmethods."""

    name: str
    priority: int

    @classmethod
    def detect(cls, path: Path) -> bool: ...

    @classmethod
    def open(cls, path: Any, **options: Any) -> FrameSequence: ...


_LayoutT = TypeVar("_LayoutT")
_LAYOUTS: dict[str, Any] = {}


def register_layout(name: str, *, priority: int = 0) -> Callable[[_LayoutT], _LayoutT]:
    """Class decorator registering a layout under ``name``.

    The class needs ``detect(path: Path) -> bool`` and ``open(path, **options) -> FrameSequence``
    classmethods. Detection tries layouts by descending ``priority`` (the generic image folder uses
    -100 so that it is tried last), later registrations first among equal priorities, so a
    user-defined layout wins over a built-in one that also matches.
    """

    def decorate(cls: _LayoutT) -> _LayoutT:
        for method in ("detect", "open"):
            if not callable(getattr(cls, method, None)):
                raise TypeError(f"layout class {cls!r} needs a {method}() classmethod")
        cls.name = name  # type: ignore[attr-defined]
        cls.priority = priority  # type: ignore[attr-defined]
        _LAYOUTS.pop(name, None)
        _LAYOUTS[name] = cls
        return cls

    return decorate


def list_layouts() -> list[str]:
    """Registered layout names in detection order."""
    return [cls.name for cls in _detection_order()]


def _detection_order() -> list[Any]:
    ordered = list(reversed(_LAYOUTS.values()))
    return sorted(ordered, key=lambda cls: -cls.priority)


def _layout_class(name: str) -> Any:
    if name not in _LAYOUTS:
        raise ConfigError(f"unknown sequence layout {name!r}; expected one of {sorted(_LAYOUTS)}")
    return _LAYOUTS[name]


def detect_layout(path: str | os.PathLike) -> str:
    """Name of the first registered layout whose ``detect`` accepts ``path``."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"sequence path {path} does not exist")
    for cls in _detection_order():
        if cls.detect(path):
            return cls.name
    raise DataError(
        f"cannot tell the layout of {path}: expected a KITTI sequence (calib.txt + image_*/), a Boreas "
        "sequence (camera/ + applanix/), a Brno recording (camera_*/video.mp4), a video file or a folder "
        f"of *.png/*.jpg frames; pass layout= one of {sorted(_LAYOUTS)} to force one"
    )


def _parse_value(text: str) -> Any:
    lowered = text.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered in ("none", "null"):
        return None
    for convert in (int, float):
        try:
            return convert(text)
        except ValueError:
            pass
    return text


def parse_spec(spec: str) -> tuple[str | None, str, dict[str, Any]]:
    """Split ``"layout:path?key=value&..."`` into ``(layout, path, options)``.

    The ``layout:`` prefix is recognised only when it names a registered layout (so Windows drive
    letters and plain paths pass through); values are parsed as int, float, bool or None when they
    look like one. ``"synth:urban?frames=40&seed=3"`` gives ``("synth", "urban", {"frames": 40,
    "seed": 3})``.
    """
    layout = None
    head, sep, query = spec.partition("?")
    prefix, colon, rest = head.partition(":")
    if colon and prefix in _LAYOUTS:
        layout, head = prefix, rest
    options: dict[str, Any] = {}
    if sep:
        for item in query.split("&"):
            if not item:
                continue
            key, eq, value = item.partition("=")
            if not eq or not key:
                raise ConfigError(f"sequence spec {spec!r}: option {item!r} is not key=value")
            options[key] = _parse_value(value)
    return layout, head, options


def _check_options(cls: Any, options: Mapping[str, Any], where: str) -> None:
    params = inspect.signature(cls.open).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return
    named = (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    accepted = [n for n, p in list(params.items())[1:] if p.kind in named]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ConfigError(
            f"{where}: unknown option(s) {unknown} for layout {cls.name!r}; accepted: {sorted(accepted)}"
        )


def _is_sequence_object(obj: Any) -> bool:
    return not isinstance(obj, str | os.PathLike | Mapping) and callable(getattr(obj, "frame", None))


_PREFIX = re.compile(r"^([A-Za-z][A-Za-z0-9_-]+):")


def _reject_unknown_prefix(spec: str, path_text: str) -> None:
    """``kittii:/data/07``: a ``word:`` prefix that names no layout and no existing path is a typo."""
    match = _PREFIX.match(path_text)
    if match is None or Path(path_text).exists():
        return
    name = match.group(1)
    close = difflib.get_close_matches(name, list(_LAYOUTS), n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise ConfigError(
        f"sequence spec {spec!r}: {name!r} is not a sequence layout (known: {', '.join(sorted(_LAYOUTS))})"
        f"{hint}"
    )


def open_sequence(source: SequenceSpec, layout: str | None = None, **options: Any) -> FrameSequence:
    """Open a sequence from a path, spec string, option mapping or existing sequence object.

    Args:
        source: a folder or file path; a ``"layout:path?key=value"`` string (``"synth:urban?frames=40"``);
            a mapping ``{"path": ..., "layout": ..., **options}``; or an object that already has
            ``frame()`` (returned unchanged).
        layout: ``"kitti" | "boreas" | "brno" | "folder" | "video" | "synth"`` or any registered name;
            detected from the path when None.
        **options: layout options (``K=``, ``fps=``, ``camera=``, ...); unknown ones raise ConfigError.

    Returns:
        An object satisfying :class:`FrameSequence`.
    """
    if _is_sequence_object(source):
        if options or layout is not None:
            raise ConfigError("open_sequence got a sequence object together with layout/options")
        return source  # type: ignore[return-value]
    if isinstance(source, Mapping):
        spec = dict(source)
        path = spec.pop("path", spec.pop("source", None))
        if path is None:
            raise ConfigError(f"sequence spec {dict(source)!r} needs a 'path' key")
        spec_layout = spec.pop("layout", None)
        return open_sequence(path, layout=layout or spec_layout, **{**spec, **options})
    if isinstance(source, str):
        spec_layout, path_text, spec_options = parse_spec(source)
        if spec_layout is None and layout is None:
            _reject_unknown_prefix(source, path_text)
        layout = layout or spec_layout
        options = {**spec_options, **options}
        path: Any = path_text
    else:
        path = Path(source)
    if layout is None:
        layout = detect_layout(path)
    cls = _layout_class(layout)
    _check_options(cls, options, f"sequence {source!s}")
    if not getattr(cls, "virtual", False):
        path = Path(path)
        if not path.exists():
            raise DataError(f"sequence path {path} does not exist (layout {layout!r})")
    return cls.open(path, **options)


class _Truncated:
    """The first ``n`` frames of a sequence (same interface, fast path kept)."""

    def __init__(self, sequence: FrameSequence, n: int) -> None:
        self._seq, self._n = sequence, min(n, len(sequence))
        self.name = getattr(sequence, "name", "sequence")
        if callable(getattr(sequence, "frame_array", None)):  # keep the ArrayFrameSequence fast path
            self.frame_array = sequence.frame_array
        if callable(getattr(sequence, "gt_depth", None)):
            self.gt_depth = sequence.gt_depth

    def __len__(self) -> int:
        return self._n

    def frame(self, index: int) -> torch.Tensor:
        if not -self._n <= index < self._n:
            raise IndexError(
                f"frame index {index} out of range for {self.name} truncated to {self._n} frames"
            )
        return self._seq.frame(index % self._n)

    @property
    def K(self) -> torch.Tensor:  # noqa: N802 (the protocol names it K)
        return self._seq.K

    @property
    def timestamps(self) -> torch.Tensor:
        return torch.as_tensor(self._seq.timestamps)[: self._n]

    @property
    def gt_poses(self) -> torch.Tensor | None:
        gt = self._seq.gt_poses
        return None if gt is None else torch.as_tensor(gt)[: self._n]


def truncate(sequence: FrameSequence, max_frames: int) -> FrameSequence:
    """The first ``max_frames`` frames of ``sequence`` as a sequence (itself when it is not longer)."""
    if isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1:
        raise ConfigError(f"max_frames must be a positive integer, got {max_frames!r}")
    return sequence if max_frames >= len(sequence) else _Truncated(sequence, max_frames)
