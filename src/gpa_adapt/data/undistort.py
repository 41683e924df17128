"""Frames undistorted once per sequence to a pinhole camera (see :mod:`gpa_adapt.data.distortion`).

A distorted sequence is wrapped by :func:`undistort_sequence`: the remap tables are computed once
(``cv2.initUndistortRectifyMap`` / ``cv2.fisheye.initUndistortRectifyMap``) and every frame costs
one ``cv2.remap`` (bilinear). The output keeps the image size and gets a new pinhole ``K`` chosen so
that **every output pixel samples inside the recorded image**: no invalid (black) border ever
reaches the loss, so no validity mask is needed. The choice starts from OpenCV's "valid pixels only"
matrix (``cv2.getOptimalNewCameraMatrix(alpha=0)``, fisheye
``estimateNewCameraMatrixForUndistortRectify(balance=0)``), which is computed from a sparse grid and
can leave a sliver of invalid pixels; the focal lengths are then scaled up about the principal point
by the smallest factor (bisection on the output border) that brings every sample inside, and the
full maps are checked. The price is a slightly narrower field of view than the recorded one. A
calibration whose coefficients are all zero is not wrapped at all (bit-identical frames, same K).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import torch

from gpa_adapt.data.distortion import LensDistortion
from gpa_adapt.data.gt_depth import depth_reader
from gpa_adapt.errors import DataError

__all__ = ["UndistortedSequence", "Undistortion", "undistort_sequence"]

_BORDER_TOLERANCE = 1e-3


class Undistortion:
    """Remap tables taking frames of a distorted camera to a pinhole camera of the same size.

    Args:
        K: ``(3, 3)`` intrinsics of the recorded (distorted) frames.
        distortion: their lens distortion.
        image_hw: ``(H, W)`` of the recorded frames (and of the output).
        where: names the source in error messages.

    Attributes:
        K: ``(3, 3)`` float64 numpy pinhole intrinsics of the undistorted frames (see the module
            docstring for how it is chosen).
        zoom: factor applied to OpenCV's all-valid focal lengths (1 when they were already valid).
    """

    def __init__(self, K: Any, distortion: LensDistortion, image_hw: tuple[int, int], where: str = "camera"):
        self.K_distorted = np.asarray(torch.as_tensor(K, dtype=torch.float64).cpu(), dtype=np.float64)
        self.distortion = distortion
        self.image_hw = (int(image_hw[0]), int(image_hw[1]))
        self.where = where
        self._K_start = self._opencv_all_valid_k()
        self.zoom = self._smallest_valid_zoom(self._K_start)
        self.K = _zoomed(self._K_start, self.zoom)
        self._maps: tuple[np.ndarray, np.ndarray] | None = None
        self._depth_maps: tuple[np.ndarray, np.ndarray] | None = None
        self._check_full_maps()
        self._check_monotonic()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_maps"] = None  # recomputed in each process (tens of MB at 1920x1200)
        state["_depth_maps"] = None
        return state

    def __repr__(self) -> str:
        h, w = self.image_hw
        return f"Undistortion({self.distortion.model}, {w}x{h}, zoom={self.zoom:.4f})"

    def _opencv_all_valid_k(self) -> np.ndarray:
        h, w = self.image_hw
        D = self.distortion.array()
        if self.distortion.model == "fisheye":
            K_new = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(
                self.K_distorted, D, (w, h), np.eye(3), balance=0.0
            )
        else:
            K_new, _ = cv2.getOptimalNewCameraMatrix(self.K_distorted, D, (w, h), 0.0, (w, h))
        K_new = np.asarray(K_new, dtype=np.float64)
        if not (np.all(np.isfinite(K_new)) and K_new[0, 0] > 0 and K_new[1, 1] > 0):
            raise DataError(
                f"{self.where}: OpenCV finds no pinhole camera for the {self.distortion.model} coefficients "
                f"{list(self.distortion.coeffs)} at {w}x{h}; are they for this image size?"
            )
        return K_new

    def _distort(self, K_new: np.ndarray, pixels: np.ndarray) -> np.ndarray:
        """Where output pixels ``(N, 2)`` of a camera with ``K_new`` sample the recorded frame."""
        rays = np.concatenate([pixels, np.ones((len(pixels), 1))], 1) @ np.linalg.inv(K_new).T
        D = self.distortion.array()
        zero = np.zeros(3)
        if self.distortion.model == "fisheye":
            projected, _ = cv2.fisheye.projectPoints(rays[None], zero, zero, self.K_distorted, D)
        else:
            projected, _ = cv2.projectPoints(rays, zero, zero, self.K_distorted, D)
        return projected.reshape(-1, 2)

    def _inside(self, sampled: np.ndarray, tolerance: float = _BORDER_TOLERANCE) -> bool:
        h, w = self.image_hw
        tol = tolerance
        x, y = sampled[..., 0], sampled[..., 1]
        finite = np.isfinite(x) & np.isfinite(y)
        return bool(np.all(finite & (x >= -tol) & (x <= w - 1 + tol) & (y >= -tol) & (y <= h - 1 + tol)))

    def _smallest_valid_zoom(self, K_start: np.ndarray) -> float:
        h, w = self.image_hw
        u, v = np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)
        border = np.concatenate(
            [
                np.stack([u, np.zeros_like(u)], 1),
                np.stack([u, np.full_like(u, h - 1)], 1),
                np.stack([np.zeros_like(v), v], 1),
                np.stack([np.full_like(v, w - 1), v], 1),
            ]
        )

        def valid(zoom: float) -> bool:  # strictly inside: OpenCV's float32 maps may differ by 1e-3 px
            return self._inside(self._distort(_zoomed(K_start, zoom), border), tolerance=0.0)

        if valid(1.0):
            return 1.0
        low, high = 1.0, 1.05
        while not valid(high):
            low, high = high, high * 1.5
            if high > 20:
                raise DataError(
                    f"{self.where}: no pinhole view of the {self.distortion.model} coefficients "
                    f"{list(self.distortion.coeffs)} stays inside the {w}x{h} image; are they for this size?"
                )
        for _ in range(40):
            mid = 0.5 * (low + high)
            low, high = (low, mid) if valid(mid) else (mid, high)
        return high

    def _float_maps(self) -> tuple[np.ndarray, np.ndarray]:
        h, w = self.image_hw
        D = self.distortion.array()
        if self.distortion.model == "fisheye":
            init = cv2.fisheye.initUndistortRectifyMap
        else:
            init = cv2.initUndistortRectifyMap
        return init(self.K_distorted, D, np.eye(3), self.K, (w, h), cv2.CV_32FC1)

    def _check_full_maps(self) -> None:
        for _ in range(20):
            map_x, map_y = self._float_maps()
            if self._inside(np.stack([map_x, map_y], -1)):
                self._maps = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
                return
            self.zoom *= 1.0 + 1e-4  # the border search and OpenCV's maps differ by float rounding
            self.K = _zoomed(self._K_start, self.zoom)
        h, w = self.image_hw
        raise DataError(
            f"{self.where}: the undistortion maps of the {self.distortion.model} coefficients "
            f"{list(self.distortion.coeffs)} leave the {w}x{h} image; are they for this image size?"
        )

    def _check_monotonic(self) -> None:
        """DataError when the radial distortion folds back inside the output's field of view."""
        h, w = self.image_hw
        corners = np.array([[0.0, 0.0, 1.0], [w - 1, 0.0, 1.0], [0.0, h - 1, 1.0], [w - 1, h - 1, 1.0]])
        rays = corners @ np.linalg.inv(self.K).T
        r = np.linspace(0.0, float(np.hypot(rays[:, 0], rays[:, 1]).max()), 2000)
        c = self.distortion.coeffs
        if self.distortion.model == "fisheye":
            theta = np.arctan(r)
            t2 = theta * theta
            radius = theta * (1 + t2 * (c[0] + t2 * (c[1] + t2 * (c[2] + t2 * c[3]))))
        else:
            k = (*c, 0.0, 0.0, 0.0, 0.0)[:8]
            r2 = r * r
            numerator = 1 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]))
            denominator = 1 + r2 * (k[5] + r2 * (k[6] + r2 * k[7]))
            radius = r * numerator / denominator
        steps = np.diff(radius)
        if np.any(steps <= 0) or not np.all(np.isfinite(radius)):
            bad = float(r[int(np.argmax(~(steps > 0)))])
            raise DataError(
                f"{self.where}: the {self.distortion.model} coefficients {list(c)} fold the image back on "
                f"itself (the distorted radius stops growing at {bad:.3f} of the focal length inside the "
                f"{w}x{h} view); they are not a usable lens model for this camera"
            )

    def maps(self) -> tuple[np.ndarray, np.ndarray]:
        """The fixed-point remap tables (``CV_16SC2`` + interpolation table), built once per process."""
        if self._maps is None:
            map_x, map_y = self._float_maps()
            self._maps = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
        return self._maps

    def apply(self, image: np.ndarray) -> np.ndarray:
        """``(H, W, C)`` recorded frame (uint8 or float32) -> the undistorted ``(H, W, C)`` frame."""
        if tuple(image.shape[:2]) != self.image_hw:
            h, w = self.image_hw
            raise DataError(
                f"{self.where}: frame is {image.shape[1]}x{image.shape[0]} but the calibration is for {w}x{h}"
            )
        map1, map2 = self.maps()
        return cv2.remap(image, map1, map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def apply_depth(self, depth: np.ndarray) -> np.ndarray:
        """``(H, W)`` recorded z-depth -> the undistorted view's, by nearest neighbour (0 stays "none").

        Undistortion keeps the optical centre and axis, so a point's z-depth is the same in both views.
        """
        if self._depth_maps is None:
            self._depth_maps = self._float_maps()
        map_x, map_y = self._depth_maps
        return cv2.remap(
            np.ascontiguousarray(depth, dtype=np.float32), map_x, map_y, cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT, borderValue=0.0,
        )  # fmt: skip


def _zoomed(K: np.ndarray, zoom: float) -> np.ndarray:
    out = K.copy()
    out[0, 0] *= zoom
    out[1, 1] *= zoom
    out[0, 1] *= zoom
    return out


class UndistortedSequence:
    """A sequence whose frames are undistorted on read; ``K`` is the pinhole K of those frames.

    Every other attribute (``files``, ``frame_indices``, ``origin``, ...) is the wrapped sequence's.

    Args:
        base: the sequence of recorded frames (``frame_array(i)`` uint8 ``(H, W, 3)`` or ``frame(i)``).
        undistortion: the remap built for ``base.K``, its distortion and frame size.
    """

    def __init__(self, base: Any, undistortion: Undistortion) -> None:
        self.base = base
        self.undistortion = undistortion
        self.name: str = base.name
        self.K = torch.tensor(undistortion.K, dtype=torch.float32)
        """``(3, 3)`` pinhole intrinsics of the undistorted frames."""
        self.K_distorted = base.K
        """``(3, 3)`` intrinsics of the recorded frames (with :attr:`distortion`)."""
        self.distortion = undistortion.distortion
        self.timestamps = base.timestamps
        self.gt_poses = base.gt_poses
        self.image_size: tuple[int, int] = undistortion.image_hw
        base_depth = depth_reader(base)
        if base_depth is not None:
            self.gt_depth = lambda index: _undistorted_depth(base_depth(index), undistortion)

    def __len__(self) -> int:
        return len(self.base)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or name == "base":
            raise AttributeError(name)
        return getattr(self.base, name)

    def __repr__(self) -> str:
        return f"UndistortedSequence({self.base!r}, {self.distortion.model})"

    def frame_array(self, index: int) -> np.ndarray:
        """Undistorted frame ``index`` as ``(H, W, 3)`` uint8 RGB (float32 if the base only has ``frame``)."""
        read = getattr(self.base, "frame_array", None)
        if read is not None:
            return self.undistortion.apply(read(index))
        frame = self.base.frame(index).permute(1, 2, 0).contiguous().numpy().astype(np.float32)
        return self.undistortion.apply(frame)

    def frame(self, index: int) -> torch.Tensor:
        """Undistorted frame ``index`` as ``(3, H, W)`` float32 RGB in ``[0, 1]``."""
        image = self.frame_array(index)
        tensor = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float()
        return tensor.div_(255.0) if image.dtype == np.uint8 else tensor


def _undistorted_depth(depth: torch.Tensor | None, undistortion: Undistortion) -> torch.Tensor | None:
    return None if depth is None else torch.from_numpy(undistortion.apply_depth(depth.numpy()))


def undistort_sequence(sequence: Any, distortion: LensDistortion | None, where: str = "camera") -> Any:
    """``sequence`` itself when there is no (or all-zero) distortion, else an :class:`UndistortedSequence`.

    ``sequence.K`` must be the intrinsics of the recorded frames; their size is ``sequence.image_size``
    (or that of the first frame).
    """
    if distortion is None or distortion.is_zero:
        return sequence
    image_hw = getattr(sequence, "image_size", None)
    if image_hw is None:
        image_hw = tuple(sequence.frame(0).shape[-2:])
    return UndistortedSequence(sequence, Undistortion(sequence.K, distortion, image_hw, where))
