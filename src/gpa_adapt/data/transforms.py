"""Window geometry (resize, centre-crop, pad) and augmentations, with intrinsics that follow exactly.

Every geometric change goes through :mod:`gpa_adapt.geometry.intrinsics` with the pixel-centre
convention of the project (pixel ``u`` has its centre at ``u``; scaling maps ``u`` to
``(u + 0.5) * s - 0.5``). Images are resized with ``cv2.INTER_AREA`` when shrinking (``INTER_LINEAR``
when enlarging) for uint8 frames and with ``torch.nn.functional.interpolate(antialias=True,
align_corners=False)`` for float frames; both sample at half-pixel offsets, consistent with that
convention. The x and y scales are applied separately, so a slightly anisotropic resize (KITTI to
518x154 is off by about 1.5 %) still gives exact intrinsics.

Augmentations are sampled once per window and applied as the same per-pixel colour map to all its
frames (so brightness constancy between frames, which the photometric loss relies on, survives):
brightness, contrast (around the window's mean grey), optional saturation and hue jitter, and a horizontal
flip that also maps ``cx -> W - 1 - cx`` and mirrors the window's camera-to-world poses,
``P' = F P F`` with ``F = diag(-1, 1, 1, 1)`` (the mirrored scene seen by mirrored cameras).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from gpa_adapt.errors import ConfigError
from gpa_adapt.geometry.intrinsics import crop_intrinsics, flip_intrinsics, resize_intrinsics

__all__ = [
    "KEEP_ASPECT",
    "RESIZE_MODES",
    "GeometryPlan",
    "WindowAugment",
    "flip_window",
    "plan_geometry",
    "resize_depth_nearest",
]

KEEP_ASPECT = "keep_aspect"
RESIZE_MODES = ("resize", "crop", "pad")
_FLIP = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=torch.float64))


@dataclass(frozen=True)
class GeometryPlan:
    """Resize ``source_hw`` to ``scaled_hw``, then cut the ``out_hw`` region starting at ``offset``.

    ``offset = (top, left)`` is positive for a crop and negative for padding (zeros).
    """

    source_hw: tuple[int, int]
    scaled_hw: tuple[int, int]
    offset: tuple[int, int]
    out_hw: tuple[int, int]

    @property
    def identity(self) -> bool:
        return self.source_hw == self.scaled_hw == self.out_hw

    def intrinsics(self, K: torch.Tensor) -> torch.Tensor:
        """``(..., 3, 3)`` intrinsics of the output from those of the source frames."""
        out = resize_intrinsics(K, self.source_hw, self.scaled_hw)
        return crop_intrinsics(out, self.offset[0], self.offset[1])

    def _crop_or_pad(self, image: Any, new: Any) -> Any:
        top, left = self.offset
        out_h, out_w = self.out_hw
        sh, sw = self.scaled_hw
        # overlap of the scaled image with the output window, in both coordinate systems
        y0, x0 = max(top, 0), max(left, 0)
        y1, x1 = min(top + out_h, sh), min(left + out_w, sw)
        new[..., y0 - top : y1 - top, x0 - left : x1 - left] = image[..., y0:y1, x0:x1]
        return new

    def apply_array(self, image: np.ndarray) -> np.ndarray:
        """``(H, W, C)`` uint8 -> ``(out_h, out_w, C)`` uint8."""
        if self.identity:
            return image
        h, w = image.shape[:2]
        sh, sw = self.scaled_hw
        if (sh, sw) != (h, w):
            shrink = sh <= h and sw <= w
            image = cv2.resize(image, (sw, sh), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        if self.scaled_hw == self.out_hw:
            return image
        chw = np.moveaxis(image, -1, 0)
        out = np.zeros((chw.shape[0], *self.out_hw), dtype=image.dtype)
        return np.moveaxis(self._crop_or_pad(chw, out), 0, -1)

    def apply_tensor(self, images: torch.Tensor) -> torch.Tensor:
        """``(..., C, H, W)`` float -> ``(..., C, out_h, out_w)``."""
        if self.identity:
            return images
        lead = images.shape[:-3]
        flat = images.reshape(-1, *images.shape[-3:])
        if self.scaled_hw != tuple(flat.shape[-2:]):
            flat = F.interpolate(
                flat, size=self.scaled_hw, mode="bilinear", align_corners=False, antialias=True
            )
        if self.scaled_hw != self.out_hw:
            out = flat.new_zeros((*flat.shape[:-2], *self.out_hw))
            flat = self._crop_or_pad(flat, out)
        return flat.reshape(*lead, *flat.shape[-3:])

    def apply_depth(self, depth: torch.Tensor) -> torch.Tensor:
        """Ground-truth depth ``(..., H, W)`` -> ``(..., out_h, out_w)``: nearest neighbour, padded with 0."""
        if self.identity:
            return depth
        depth = resize_depth_nearest(depth, self.scaled_hw)
        if self.scaled_hw == self.out_hw:
            return depth
        return self._crop_or_pad(depth, depth.new_zeros((*depth.shape[:-2], *self.out_hw)))


def resize_depth_nearest(depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Resample depth ``(..., H, W)`` to ``size = (H', W')`` by nearest neighbour at pixel centres.

    Output pixel ``v`` takes source pixel ``floor((v + 0.5) * H / H')`` (the project's pixel-centre
    convention), so every value is one that was measured: depth is never interpolated across holes
    (0) or object edges, and sparse ground truth stays sparse.
    """
    size = (int(size[0]), int(size[1]))
    if tuple(depth.shape[-2:]) == size:
        return depth
    flat = depth.reshape(-1, 1, *depth.shape[-2:])
    out = F.interpolate(flat, size=size, mode="nearest-exact")
    return out.reshape(*depth.shape[:-2], *size)


def _target_size(source_hw: tuple[int, int], resize: Any, width: int, multiple: int) -> tuple[int, int]:
    if resize is None:
        return source_hw
    if isinstance(resize, str):
        if resize != KEEP_ASPECT:
            raise ConfigError(f"resize must be (H, W), {KEEP_ASPECT!r} or None, got {resize!r}")
        height = max(multiple, round(source_hw[0] * width / source_hw[1] / multiple) * multiple)
        return int(height), int(width)
    if isinstance(resize, int):
        return int(resize), int(resize)
    try:
        height, width_out = (int(v) for v in resize)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"resize must be (H, W), an int, {KEEP_ASPECT!r} or None, got {resize!r}") from err
    if height < 1 or width_out < 1:
        raise ConfigError(f"resize must be positive, got {resize!r}")
    return height, width_out


def plan_geometry(
    source_hw: tuple[int, int],
    resize: Any = None,
    mode: str = "resize",
    *,
    width: int = 518,
    multiple: int = 14,
) -> GeometryPlan:
    """How to bring frames of ``source_hw`` to the requested size.

    Args:
        source_hw: ``(H, W)`` of the stored frames.
        resize: ``(H, W)``, an int (square), ``"keep_aspect"`` (``width`` wide, height the multiple of
            ``multiple`` nearest to the source aspect: KITTI 1226x370 -> 518x154) or None (unchanged).
        mode: ``"resize"`` (stretch to the size, x and y scaled separately), ``"crop"`` (scale to cover
            the size keeping the aspect, then centre-crop) or ``"pad"`` (scale to fit inside, then
            centre-pad with zeros).
    """
    if mode not in RESIZE_MODES:
        raise ConfigError(f"mode must be one of {RESIZE_MODES}, got {mode!r}")
    source_hw = (int(source_hw[0]), int(source_hw[1]))
    out_hw = _target_size(source_hw, resize, width, multiple)
    h, w = source_hw
    if mode == "resize" or out_hw == source_hw:
        return GeometryPlan(source_hw, out_hw, (0, 0), out_hw)
    if mode == "crop":
        scale = max(out_hw[0] / h, out_hw[1] / w)
        scaled = (max(out_hw[0], round(h * scale)), max(out_hw[1], round(w * scale)))
        offset = ((scaled[0] - out_hw[0]) // 2, (scaled[1] - out_hw[1]) // 2)
    else:
        scale = min(out_hw[0] / h, out_hw[1] / w)
        scaled = (min(out_hw[0], max(1, round(h * scale))), min(out_hw[1], max(1, round(w * scale))))
        offset = (-((out_hw[0] - scaled[0]) // 2), -((out_hw[1] - scaled[1]) // 2))
    return GeometryPlan(source_hw, scaled, offset, out_hw)


def flip_window(window: dict[str, Any]) -> dict[str, Any]:
    """Horizontally flip a window: images, ``cx -> W - 1 - cx`` and poses ``P' = F P F``."""
    out = dict(window)
    images = window["images"]
    out["images"] = images.flip(-1)
    out["intrinsics"] = flip_intrinsics(window["intrinsics"], images.shape[-1])
    if "poses" in window:
        poses = window["poses"]
        flip = _FLIP.to(device=poses.device, dtype=poses.dtype)
        out["poses"] = flip @ poses @ flip
    return out


def _grey(images: torch.Tensor) -> torch.Tensor:
    weights = images.new_tensor([0.299, 0.587, 0.114]).view(3, 1, 1)
    return (images * weights).sum(-3, keepdim=True)


@dataclass(frozen=True)
class WindowAugment:
    """Photometric jitter and horizontal flip, sampled once per window.

    Args:
        brightness: multiply by a factor drawn from ``[1 - b, 1 + b]``.
        contrast: scale around the window's mean grey by a factor from ``[1 - c, 1 + c]``.
        saturation: blend with the grey image by a factor from ``[1 - s, 1 + s]``.
        hue: rotate the hue by a fraction of a turn from ``[-h, h]`` (``h <= 0.5``).
        flip_prob: probability of a horizontal flip.
    """

    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.0
    hue: float = 0.0
    flip_prob: float = 0.5

    def __post_init__(self) -> None:
        for name in ("brightness", "contrast", "saturation"):
            value = getattr(self, name)
            if not 0 <= value < 1:
                raise ConfigError(f"augment {name} must be in [0, 1), got {value!r}")
        if not 0 <= self.hue <= 0.5:
            raise ConfigError(f"augment hue must be in [0, 0.5], got {self.hue!r}")
        if not 0 <= self.flip_prob <= 1:
            raise ConfigError(f"augment flip_prob must be in [0, 1], got {self.flip_prob!r}")

    @classmethod
    def from_config(cls, config: WindowAugment | Mapping[str, Any] | bool | None) -> WindowAugment | None:
        """An augmentation from a mapping of its fields, True (defaults), or None/False (none)."""
        if config is None or config is False:
            return None
        if config is True:
            return cls()
        if isinstance(config, WindowAugment):
            return config
        if isinstance(config, Mapping):
            unknown = sorted(set(config) - set(cls.__dataclass_fields__))
            if unknown:
                raise ConfigError(
                    f"unknown augment option(s) {unknown}; accepted: {sorted(cls.__dataclass_fields__)}"
                )
            return cls(**config)
        raise ConfigError(f"augment must be a mapping, a bool or None, got {config!r}")

    def sample(self, generator: torch.Generator) -> dict[str, float | bool]:
        """Draw this window's parameters (brightness, contrast, saturation and hue factors, flip)."""
        u = torch.rand(5, generator=generator, dtype=torch.float64).tolist()
        return {
            "brightness": 1.0 + self.brightness * (2 * u[0] - 1),
            "contrast": 1.0 + self.contrast * (2 * u[1] - 1),
            "saturation": 1.0 + self.saturation * (2 * u[2] - 1),
            "hue": self.hue * (2 * u[3] - 1),
            "flip": u[4] < self.flip_prob,
        }

    def apply(self, window: dict[str, Any], params: Mapping[str, float | bool]) -> dict[str, Any]:
        """Apply drawn ``params`` to every frame of ``window`` (images ``(S, 3, H, W)`` in [0, 1])."""
        images = window["images"]
        if params["brightness"] != 1.0:
            images = (images * params["brightness"]).clamp_(0.0, 1.0)
        if params["contrast"] != 1.0:
            mean = _grey(images).mean()  # one pivot for the window: the same map for every frame
            images = ((images - mean) * params["contrast"] + mean).clamp_(0.0, 1.0)
        if params["saturation"] != 1.0:
            grey = _grey(images)
            images = ((images - grey) * params["saturation"] + grey).clamp_(0.0, 1.0)
        if params["hue"] != 0.0:
            import kornia.enhance

            images = kornia.enhance.adjust_hue(images, params["hue"] * 2 * math.pi).clamp_(0.0, 1.0)
        out = {**window, "images": images}
        return flip_window(out) if params["flip"] else out

    def __call__(self, window: dict[str, Any], generator: torch.Generator) -> dict[str, Any]:
        return self.apply(window, self.sample(generator))
