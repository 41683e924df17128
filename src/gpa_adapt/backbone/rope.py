"""2-D rotary position embedding of the aggregator (rotate-half layout, rows then columns)."""

from __future__ import annotations

import weakref

import torch
from torch import Tensor, nn

from gpa_adapt.errors import ConfigError

__all__ = ["RotaryPositionEmbedding2D", "patch_positions"]


def patch_positions(grid_h: int, grid_w: int, num_special: int, device: torch.device | None = None) -> Tensor:
    """Integer ``(row, col)`` positions ``(num_special + grid_h*grid_w, 2)``.

    Patch ``(r, c)`` gets ``(r + 1, c + 1)`` (row-major order); the special tokens get ``(0, 0)``,
    which leaves them unrotated.
    """
    rows = torch.arange(1, grid_h + 1, device=device).repeat_interleave(grid_w)
    cols = torch.arange(1, grid_w + 1, device=device).repeat(grid_h)
    patches = torch.stack([rows, cols], dim=-1)
    special = torch.zeros(num_special, 2, dtype=patches.dtype, device=device)
    return torch.cat([special, patches], dim=0)


class RotaryPositionEmbedding2D(nn.Module):
    """Rotates the first half of each head vector by the row position and the second half by the column.

    Within one half of size ``d``, component ``j`` and ``j + d/2`` form a pair rotated by
    ``p * base^(-2j/d)``. Holds no parameters.

    Implementation: one pass over the whole head vector, ``x * cos + swap(x) * signed_sin`` with
    ``swap`` exchanging the two quarters of each half and the rotate-half sign folded into the sine
    table (``(-a) * s == a * (-s)`` exactly, so the result is bit-identical to rotating each half
    separately). The ``cos`` / ``sin`` tables depend only on the positions: they are computed once
    per positions tensor and dtype and reused by every block of a forward (outside ``torch.compile``).
    """

    _CACHE_SIZE = 4

    def __init__(self, base: float = 100.0) -> None:
        super().__init__()
        if base <= 0:
            raise ConfigError(f"aggregator.rope_freq must be positive (VGGT always uses RoPE), got {base}")
        self.base = float(base)
        self._tables: dict[tuple, tuple[weakref.ref, Tensor, Tensor]] = {}

    def __getstate__(self) -> dict:
        """Pickling (``torch.save(model)``, spawn) drops the cached tables (they hold weak references)."""
        state = super().__getstate__() if hasattr(super(), "__getstate__") else self.__dict__
        return {**state, "_tables": {}}

    def _half_angles(self, pos: Tensor, dim: int) -> Tensor:
        """``(batch | 1, tokens, dim)`` angles of one half (``dim`` = half the head size)."""
        inv_freq = 1.0 / (self.base ** (torch.arange(0, dim, 2, device=pos.device).float() / dim))
        angles = pos.to(torch.float32)[..., None] * inv_freq
        return torch.cat([angles, angles], dim=-1)

    def tables(self, positions: Tensor, head_dim: int, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """``(cos, signed_sin)`` of shape ``(batch | 1, 1, tokens, head_dim)`` in ``dtype``."""
        version = -1 if positions.is_inference() else positions._version  # inference tensors have none
        key = (id(positions), version, head_dim, dtype, positions.device)
        caching = not torch.compiler.is_compiling()
        if caching:
            hit = self._tables.get(key)
            if hit is not None and hit[0]() is positions:
                return hit[1], hit[2]
        half = head_dim // 2
        rows = self._half_angles(positions[..., 0], half)[:, None]
        cols = self._half_angles(positions[..., 1], half)[:, None]
        quarter = half // 2
        cos = torch.cat([rows.cos(), cols.cos()], dim=-1).to(dtype)
        sin_rows, sin_cols = rows.sin(), cols.sin()
        sin = torch.cat(
            [
                -sin_rows[..., :quarter],
                sin_rows[..., quarter:],
                -sin_cols[..., :quarter],
                sin_cols[..., quarter:],
            ],
            dim=-1,
        ).to(dtype)
        if caching:
            if len(self._tables) >= self._CACHE_SIZE:
                self._tables.pop(next(iter(self._tables)))
            tables = self._tables  # the entry goes when its positions tensor does
            self._tables[key] = (weakref.ref(positions, lambda _ref: tables.pop(key, None)), cos, sin)
        return cos, sin

    def forward(self, x: Tensor, positions: Tensor) -> Tensor:
        """Rotate ``x (batch, heads, tokens, head_dim)`` by integer ``positions (batch | 1, tokens, 2)``."""
        head_dim = x.shape[-1]
        cos, sin = self.tables(positions, head_dim, x.dtype)
        q = head_dim // 4
        swapped = torch.cat([x[..., q : 2 * q], x[..., :q], x[..., 3 * q :], x[..., 2 * q : 3 * q]], dim=-1)
        out = x * cos
        return out.add_(swapped.mul_(sin))
