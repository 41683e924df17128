"""Band-limited procedural patterns evaluated from surface coordinates.

Every pattern is a pure function of a surface point ``(u, v)`` in metres and an integer seed, so the
same 3-D point gets the same colour in every view. Each pattern also takes the pixel's footprint on
the surface (metres per pixel); detail finer than about two pixels is faded to its mean instead of
being point-sampled, which keeps textures free of aliasing and therefore consistent between frames
at different distances (the property the photometric losses rely on).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = ["fbm", "grid_lines", "hash_unit", "stripe_coverage", "value_noise"]

_SIDE = 256
_VALUES = torch.as_tensor(np.random.default_rng(0x5EED).random(_SIDE * _SIDE), dtype=torch.float32)
"""Fixed random lattice values, a 256 x 256 table (patterns repeat every 256 lattice cells)."""


def _seed_offsets(seed: Tensor | int) -> tuple[Tensor, Tensor]:
    """Per-seed lattice offsets into the value table (int32, products stay below 2^31)."""
    s = torch.as_tensor(seed).to(torch.int32) & 0xFFFF
    return ((s * 0x6F35) >> 4) & (_SIDE - 1), ((s * 0x4B1D + 0x2C1B) >> 7) & (_SIDE - 1)


def _lookup(a: Tensor, b: Tensor) -> Tensor:
    index = (a & (_SIDE - 1)) * _SIDE + (b & (_SIDE - 1))
    return _VALUES.index_select(0, index.reshape(-1)).reshape(index.shape)


def hash_unit(ix: Tensor, iy: Tensor, seed: Tensor | int) -> Tensor:
    """Deterministic pseudo-random value in ``[0, 1)`` per integer lattice point and seed (broadcasts)."""
    offset_x, offset_y = _seed_offsets(seed)
    return _lookup(ix.to(torch.int32) + offset_x, iy.to(torch.int32) + offset_y)


def value_noise(u: Tensor, v: Tensor, seed: Tensor | int) -> Tensor:
    """Smooth value noise with unit lattice spacing, values in ``[0, 1]``; broadcast shape of the inputs."""
    fu, fv = torch.floor(u), torch.floor(v)
    offset_x, offset_y = _seed_offsets(seed)
    a = fu.to(torch.int32) + offset_x
    b = fv.to(torch.int32) + offset_y
    tu, tv = u - fu, v - fv
    su, sv = tu * tu * (3.0 - 2.0 * tu), tv * tv * (3.0 - 2.0 * tv)
    n00, n10, n01, n11 = _lookup(torch.stack([a, a + 1, a, a + 1]), torch.stack([b, b, b + 1, b + 1]))
    return torch.lerp(torch.lerp(n00, n10, su), torch.lerp(n01, n11, su), sv)


def _detail_weight(frequency: float | Tensor, footprint: Tensor) -> Tensor:
    """1 for features spanning >= 4 pixels, fading to 0 at the Nyquist limit (2 pixels)."""
    return ((0.5 - frequency * footprint) * 4.0).clamp(0.0, 1.0)


def fbm(
    u: Tensor,
    v: Tensor,
    seed: Tensor | int,
    footprint: Tensor,
    base_frequency: float,
    octaves: int = 4,
    gain: float = 0.55,
) -> Tensor:
    """Fractal value noise (``octaves`` octaves from ``base_frequency`` cycles/m), zero mean, ~[-1, 1].

    Octaves too fine for the pixel footprint are replaced by their mean (0). All octaves are
    evaluated in one batched call.
    """
    k = torch.arange(octaves, dtype=torch.float32)[:, None]
    frequency = base_frequency * 2.0**k
    amplitude = gain**k
    seeds = torch.as_tensor(seed)[None] + 1013 * torch.arange(octaves, dtype=torch.int64)[:, None]
    noise = value_noise(u[None] * frequency + 17.0 * k, v[None] * frequency - 31.0 * k, seeds)
    weighted = amplitude * _detail_weight(frequency, footprint[None]) * (noise - 0.5)
    return weighted.sum(0) * (4.0 / float(amplitude.sum()))


def stripe_coverage(x: Tensor, low: float | Tensor, high: float | Tensor, footprint: Tensor) -> Tensor:
    """Fraction of a pixel of width ``footprint`` centred at ``x`` that lies inside ``[low, high]``."""
    half = 0.5 * footprint.clamp_min(1e-6)
    overlap = torch.minimum(x + half, torch.as_tensor(high)) - torch.maximum(x - half, torch.as_tensor(low))
    return (overlap / (2.0 * half)).clamp(0.0, 1.0)


def grid_lines(x: Tensor, period: float | Tensor, width: float | Tensor, footprint: Tensor) -> Tensor:
    """Coverage of periodic lines of ``width`` every ``period`` metres (antialiased, faded to mean)."""
    period = torch.as_tensor(period, dtype=x.dtype)
    width = torch.as_tensor(width, dtype=x.dtype)
    distance = torch.abs(torch.remainder(x / period + 0.5, 1.0) - 0.5) * period
    sharp = ((0.5 * width - distance) / footprint.clamp_min(1e-6) + 0.5).clamp(0.0, 1.0)
    blend = _detail_weight(1.0 / period, footprint)
    return blend * sharp + (1.0 - blend) * (width / period)
