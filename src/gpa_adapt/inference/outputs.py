"""Writers for chained inference outputs: depth maps, confidence, a streamed PLY point cloud, progress."""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np
import torch

from gpa_adapt.errors import DataError
from gpa_adapt.files import atomic_open, atomic_write_text, write_image
from gpa_adapt.geometry.camera import backproject
from gpa_adapt.inference.types import ChainedFrame

__all__ = [
    "LOOPS_HEADER",
    "PlyWriter",
    "Progress",
    "read_depth_png",
    "write_array",
    "write_depth",
    "write_loops",
]

DEPTH_PNG_SCALE = 1000.0
"""16-bit depth PNGs store millimetres (value / 1000 = metres); 0 means invalid; saturates at 65.535 m."""


def write_depth(path: Path, depth: np.ndarray, fmt: str) -> Path:
    """Write ``(H, W)`` metric depth as a 16-bit PNG in mm (``fmt="png"``) or float32 ``.npy``
    (through the atomic writer: a depth file is complete or absent)."""
    if fmt == "png":
        mm = np.clip(np.nan_to_num(depth, nan=0.0, posinf=0.0) * DEPTH_PNG_SCALE, 0, 65535)
        return write_image(path.with_suffix(".png"), np.round(mm).astype(np.uint16))
    if fmt == "npy":
        return write_array(path.with_suffix(".npy"), depth.astype(np.float32))
    raise DataError(f"save_depth must be 'png', 'npy' or None, got {fmt!r}")


def write_array(path: Path, array: np.ndarray) -> Path:
    """Write ``array`` as a ``.npy`` file (no pickle) through the atomic writer."""
    with atomic_open(path, "wb") as handle:
        np.save(handle, array, allow_pickle=False)
    return Path(path)


def read_depth_png(path: str | Path) -> np.ndarray:
    """Metric depth ``(H, W)`` float32 from a 16-bit millimetre PNG written by :func:`write_depth`."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None or image.dtype != np.uint16 or image.ndim != 2:
        raise DataError(f"{path} is not a single-channel 16-bit depth PNG")
    return image.astype(np.float32) / DEPTH_PNG_SCALE


class PlyWriter:
    """Streams coloured points into a binary little-endian PLY (the vertex count goes in at the end).

    Points are buffered in a temporary file beside the output, so memory stays flat; :meth:`close`
    writes the header and the points to ``path``.
    """

    _record = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])

    def __init__(self, path: Path, *, pixel_stride: int = 4, conf_quantile: float = 0.25) -> None:
        self.path = Path(path)
        self.pixel_stride, self.conf_quantile = pixel_stride, conf_quantile
        # closed by close() (or __exit__): the buffer lives as long as the writer
        self._tmp: BinaryIO = tempfile.TemporaryFile(dir=self.path.parent)  # noqa: SIM115
        self.count = 0

    def add(self, frame: ChainedFrame, image: torch.Tensor | None) -> None:
        """Add the valid, confident pixels of ``frame``; ``image`` ``(3, H, W)`` in [0, 1] colours them."""
        s = self.pixel_stride
        depth = frame.depth.to(torch.float64)[::s, ::s]
        # pixel (s*u', s*v') of the full map is pixel (u', v') of the subsample: K' = diag(1/s, 1/s, 1) K
        K = frame.intrinsics.to(torch.float64).clone()
        K[:2] /= s
        valid = (depth > 0) & torch.isfinite(depth)
        if frame.conf is not None:
            conf = frame.conf[::s, ::s]
            if valid.any():
                valid &= conf >= torch.quantile(conf[valid].float(), self.conf_quantile)
        pts = backproject(depth, K)[valid]
        pose = frame.pose.to(torch.float64)
        pts = pts @ pose[:3, :3].T + pose[:3, 3]
        rec = np.empty(pts.shape[0], dtype=self._record)
        xyz = pts.numpy().astype(np.float32)
        rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        if image is None:
            rgb = np.full((pts.shape[0], 3), 200, np.uint8)
        else:
            rgb = (
                (image[:, ::s, ::s].permute(1, 2, 0)[valid].clamp(0, 1) * 255).round().to(torch.uint8).numpy()
            )
        rec["r"], rec["g"], rec["b"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        self._tmp.write(rec.tobytes())
        self.count += pts.shape[0]

    def __enter__(self) -> PlyWriter:
        return self

    def __exit__(self, *exc) -> None:
        if not self._tmp.closed:
            self._tmp.close()

    def close(self) -> Path:
        header = (
            "ply\nformat binary_little_endian 1.0\ncomment written by gpa-adapt\n"
            f"element vertex {self.count}\nproperty float x\nproperty float y\nproperty float z\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
        )
        self._tmp.seek(0)
        with atomic_open(self.path, "wb") as out:
            out.write(header.encode("ascii"))
            shutil.copyfileobj(self._tmp, out)
        self._tmp.close()
        return self.path

    @staticmethod
    def read(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
        """Points ``(N, 3)`` float32 and colours ``(N, 3)`` uint8 of a PLY written by this class."""
        data = Path(path).read_bytes()
        end = data.find(b"end_header\n")
        if not data.startswith(b"ply\n") or end < 0:
            raise DataError(f"{path} is not a PLY file")
        header = data[:end].decode("ascii").splitlines()
        count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
        rec = np.frombuffer(data[end + len(b"end_header\n") :], dtype=PlyWriter._record, count=count)
        xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
        return xyz, np.stack([rec["r"], rec["g"], rec["b"]], axis=1)


class Progress:
    """A progress bar on stderr: tqdm when installed, else a one-line ``\\r`` counter."""

    def __init__(self, total: int, desc: str, enabled: bool = True) -> None:
        self.total, self.desc, self.enabled, self.n = total, desc, enabled, 0
        self._bar = None
        if enabled:
            try:
                from tqdm import tqdm
            except ImportError:
                tqdm = None
            if tqdm is not None:
                self._bar = tqdm(total=total, desc=desc, unit="win", file=sys.stderr, leave=False)

    def update(self, n: int = 1) -> None:
        self.n += n
        if self._bar is not None:
            self._bar.update(n)
        elif self.enabled:
            sys.stderr.write(f"\r{self.desc}: {self.n}/{self.total} windows")
            sys.stderr.flush()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        elif self.enabled:
            sys.stderr.write("\n")


LOOPS_HEADER = "# frame_i frame_j similarity accepted residual agreement reason"
"""``loops.txt``: one loop candidate per line, space separated, after this header line."""


def write_loops(path: Path, records) -> Path:
    """Write loop candidates (:class:`~gpa_adapt.inference.LoopRecord`) to ``path`` (:data:`LOOPS_HEADER`).

    ``accepted`` is 0 or 1; ``residual`` and ``agreement`` are ``nan`` when not computed; ``reason`` has
    its spaces replaced by ``_`` so every line has the same number of fields.
    """
    lines = [LOOPS_HEADER]
    for r in records:
        lines.append(
            f"{r.i} {r.j} {r.similarity:.6f} {int(bool(r.accepted))} {r.residual:.6g} {r.agreement:.6g}"
            f" {(r.reason or '-').replace(' ', '_')}"
        )
    return atomic_write_text(path, "\n".join(lines) + "\n")
