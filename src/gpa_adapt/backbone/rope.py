"""2-D rotary position embedding of the aggregator (rotate-half layout, rows then columns)."""

from __future__ import annotations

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


def _rotate_half(x: Tensor) -> Tensor:
    first, second = x.chunk(2, dim=-1)
    return torch.cat([-second, first], dim=-1)


class RotaryPositionEmbedding2D(nn.Module):
    """Rotates the first half of each head vector by the row position and the second half by the column.

    Within one half of size ``d``, component ``j`` and ``j + d/2`` form a pair rotated by
    ``p * base^(-2j/d)``. Holds no parameters.
    """

    def __init__(self, base: float = 100.0) -> None:
        super().__init__()
        if base <= 0:
            raise ConfigError(f"aggregator.rope_freq must be positive (VGGT always uses RoPE), got {base}")
        self.base = float(base)

    def _rotate(self, x: Tensor, pos: Tensor) -> Tensor:
        dim = x.shape[-1]
        inv_freq = 1.0 / (self.base ** (torch.arange(0, dim, 2, device=x.device).float() / dim))
        angles = pos.to(torch.float32)[..., None] * inv_freq
        angles = torch.cat([angles, angles], dim=-1)[:, None]
        cos, sin = angles.cos().to(x.dtype), angles.sin().to(x.dtype)
        return x * cos + _rotate_half(x) * sin

    def forward(self, x: Tensor, positions: Tensor) -> Tensor:
        """Rotate ``x (batch, heads, tokens, head_dim)`` by integer ``positions (batch | 1, tokens, 2)``."""
        half = x.shape[-1] // 2
        rows = self._rotate(x[..., :half], positions[..., 0])
        cols = self._rotate(x[..., half:], positions[..., 1])
        return torch.cat([rows, cols], dim=-1)
