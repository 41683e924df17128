"""Gaussian image levels of the reconstruction (``loss.blur_sigmas``).

From poses or depth that are several pixels wrong the sharp SSIM+L1 is a narrow basin; the same
reconstruction on blurred copies of the images has a wide one (the coarse levels of direct
odometry), and the sharp level keeps the precision. ``benchmarks/objective_oracle.py`` measures both.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import kornia
from torch import Tensor

from gpa_adapt.errors import ConfigError
from gpa_adapt.losses.loss_config import plain_config

__all__ = ["blur_levels", "gaussian_blur"]


def gaussian_blur(images: Tensor, sigma: float) -> Tensor:
    """``images`` ``(N, C, H, W)`` smoothed by an isotropic Gaussian of ``sigma`` pixels (reflected
    borders; the kernel spans 3 sigma each side, cut to what the image's size allows)."""
    radius = min(math.ceil(3.0 * sigma), images.shape[-2] - 1, images.shape[-1] - 1)
    size = 2 * max(radius, 1) + 1
    return kornia.filters.gaussian_blur2d(images, (size, size), (sigma, sigma), border_type="reflect")


def blur_levels(value: Any) -> tuple[float, ...]:
    """``loss.blur_sigmas`` checked: a tuple of positive sigmas (pixels); None or empty is no levels."""
    value = plain_config(value)
    if value is None:
        return ()
    if isinstance(value, str | bytes) or not isinstance(value, Sequence):
        raise ConfigError(f"loss.blur_sigmas must be a list of positive numbers (pixels), got {value!r}")
    sigmas = []
    for item in value:
        number = isinstance(item, int | float) and not isinstance(item, bool)
        if not (number and math.isfinite(item) and item > 0):
            raise ConfigError(
                f"loss.blur_sigmas: {item!r} is not a positive number of pixels (list {list(value)!r});"
                " the sharp images are always a level, so 0 is not needed"
            )
        sigmas.append(float(item))
    return tuple(sigmas)
