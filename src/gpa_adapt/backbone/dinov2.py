"""DINOv2-style ViT patch embedder with registers (ViT-L/14 + 4 registers in VGGT-1B)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from gpa_adapt.backbone.config import DinoConfig
from gpa_adapt.backbone.layers import Block
from gpa_adapt.errors import ConfigError, DataError

__all__ = ["DinoVisionTransformer", "PatchEmbed"]


class PatchEmbed(nn.Module):
    """Non-overlapping ``patch x patch`` convolution, ``(N, 3, H, W) -> (N, H/p * W/p, dim)`` row-major."""

    def __init__(self, patch_size: int, in_chans: int, embed_dim: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        height, width = x.shape[-2:]
        if height % self.patch_size or width % self.patch_size:
            raise DataError(
                f"image size {height}x{width} is not a multiple of the patch size {self.patch_size}"
            )
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoVisionTransformer(nn.Module):
    """ViT with class token, learned (resizable) position table and register tokens.

    ``forward(x (N, 3, H, W)) -> (N, H/p * W/p, dim)``: the final-normed patch tokens (class and
    register tokens dropped).
    """

    def __init__(self, cfg: DinoConfig) -> None:
        super().__init__()
        if cfg.img_size % cfg.patch_size:
            raise ConfigError(
                f"patch_embed.img_size {cfg.img_size} is not a multiple of patch_size {cfg.patch_size}"
            )
        self.cfg = cfg
        dim = cfg.embed_dim
        grid = cfg.img_size // cfg.patch_size
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, dim))
        if cfg.num_register_tokens:
            self.register_tokens = nn.Parameter(torch.zeros(1, cfg.num_register_tokens, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim), requires_grad=False)
        self.patch_embed = PatchEmbed(cfg.patch_size, cfg.in_chans, dim)
        self.blocks = nn.ModuleList(
            [
                Block(
                    dim,
                    cfg.num_heads,
                    mlp_ratio=cfg.mlp_ratio,
                    qkv_bias=cfg.qkv_bias,
                    proj_bias=cfg.proj_bias,
                    ffn_bias=cfg.ffn_bias,
                    init_values=cfg.init_values,
                    qk_norm=cfg.qk_norm,
                    norm_eps=1e-6,
                )
                for _ in range(cfg.depth)
            ]
        )
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.gradient_checkpointing = False
        self._init_weights()

    def _init_weights(self) -> None:
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        if self.cfg.num_register_tokens:
            nn.init.normal_(self.register_tokens, std=1e-6)

    def interpolate_pos_encoding(self, grid_h: int, grid_w: int, dtype: torch.dtype) -> Tensor:
        """Position table for a ``grid_h x grid_w`` patch grid, ``(1, 1 + grid_h*grid_w, dim)``.

        The stored square grid is resized with antialiased bicubic interpolation in float32.
        """
        table = self.pos_embed
        stored = math.isqrt(table.shape[1] - 1)
        if (grid_h, grid_w) == (stored, stored):
            return table.to(dtype)
        dim = table.shape[-1]
        class_entry, grid_table = table[:, :1].float(), table[:, 1:].float()
        grid_table = grid_table.reshape(1, stored, stored, dim).permute(0, 3, 1, 2)
        offset = self.cfg.interpolate_offset
        if offset:
            scale = ((grid_h + offset) / stored, (grid_w + offset) / stored)
            grid_table = F.interpolate(
                grid_table, scale_factor=scale, mode="bicubic", antialias=self.cfg.interpolate_antialias
            )
        else:
            grid_table = F.interpolate(
                grid_table, size=(grid_h, grid_w), mode="bicubic", antialias=self.cfg.interpolate_antialias
            )
        grid_table = grid_table.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, dim)
        return torch.cat([class_entry, grid_table], dim=1).to(dtype)

    def forward(self, x: Tensor) -> Tensor:
        grid_h, grid_w = x.shape[-2] // self.cfg.patch_size, x.shape[-1] // self.cfg.patch_size
        tokens = self.patch_embed(x)
        tokens = torch.cat([self.cls_token.expand(tokens.shape[0], -1, -1), tokens], dim=1)
        tokens = tokens + self.interpolate_pos_encoding(grid_h, grid_w, tokens.dtype)
        num_reg = self.cfg.num_register_tokens
        if num_reg:
            registers = self.register_tokens.expand(tokens.shape[0], -1, -1)
            tokens = torch.cat([tokens[:, :1], registers, tokens[:, 1:]], dim=1)
        for block in self.blocks:
            if self.gradient_checkpointing and torch.is_grad_enabled():
                tokens = checkpoint(block, tokens, use_reentrant=False)
            else:
                tokens = block(tokens)
        return self.norm(tokens)[:, 1 + num_reg :]
