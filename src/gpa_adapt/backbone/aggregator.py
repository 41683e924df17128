"""Alternating-attention aggregator: per-frame and all-frame (global) transformer blocks.

Input images ``(B, S, 3, H, W)`` in [0, 1]; output is one ``(B, S, P, 2*dim)`` tensor per
alternation layer (frame-block output in the first ``dim`` channels, global-block output in the
last) and ``patch_start_idx`` (``1 + num_register_tokens``).

``forward(images, keep_layers=(4, 11, 17, 23))`` keeps only those layers: the list still has
``depth`` entries indexed by layer number, ``None`` where a layer was not kept, so heads index it as
before. At S = 100 frames this is the difference between 24 and 4-5 stored ``(B, S, P, 2*dim)``
tensors; the values of the kept layers are bit-identical to the full run.
"""

from __future__ import annotations

from collections.abc import Collection

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from gpa_adapt.backbone.config import AggregatorConfig
from gpa_adapt.backbone.dinov2 import DinoVisionTransformer
from gpa_adapt.backbone.layers import Block
from gpa_adapt.backbone.rope import RotaryPositionEmbedding2D, patch_positions
from gpa_adapt.errors import ConfigError, DataError

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "Aggregator"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _first_and_rest(token: Tensor, batch: int, frames: int) -> Tensor:
    """Index 0 of ``token (1, 2, n, C)`` for frame 0, index 1 for frames 1..S-1 -> ``(B*S, n, C)``."""
    first = token[:, :1].expand(batch, 1, *token.shape[2:])
    rest = token[:, 1:].expand(batch, frames - 1, *token.shape[2:])
    return torch.cat([first, rest], dim=1).reshape(batch * frames, *token.shape[2:])


class Aggregator(nn.Module):
    """DINOv2 patch embedder followed by ``depth`` frame blocks and ``depth`` global blocks.

    Set ``gradient_checkpointing = True`` to recompute every block (embedder included) in the
    backward pass (non-reentrant ``torch.utils.checkpoint``); it is off by default.
    """

    def __init__(self, cfg: AggregatorConfig) -> None:
        super().__init__()
        if sorted(cfg.aa_order) != ["frame", "global"]:
            raise ConfigError(
                f"aggregator.aa_order must order 'frame' and 'global' once each, got {cfg.aa_order}"
            )
        if cfg.aa_block_size < 1 or cfg.depth % cfg.aa_block_size:
            raise ConfigError(
                f"aggregator.depth {cfg.depth} is not divisible by "
                f"aggregator.aa_block_size {cfg.aa_block_size}"
            )
        if cfg.patch_embed.embed_dim != cfg.embed_dim or cfg.patch_embed.patch_size != cfg.patch_size:
            raise ConfigError(
                f"aggregator.patch_embed (dim {cfg.patch_embed.embed_dim}, "
                f"patch {cfg.patch_embed.patch_size}) "
                f"does not match the aggregator (dim {cfg.embed_dim}, patch {cfg.patch_size})"
            )
        if (cfg.embed_dim // cfg.num_heads) % 4:
            raise ConfigError(
                f"aggregator head dim {cfg.embed_dim // cfg.num_heads} must be a multiple of 4 for 2-D RoPE"
            )
        self.cfg = cfg
        dim = cfg.embed_dim
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, dim) * 1e-6)
        self.register_token = nn.Parameter(torch.randn(1, 2, cfg.num_register_tokens, dim) * 1e-6)
        self.patch_start_idx = 1 + cfg.num_register_tokens
        self.patch_embed = DinoVisionTransformer(cfg.patch_embed)
        self.rope = RotaryPositionEmbedding2D(cfg.rope_freq)
        self.frame_blocks = nn.ModuleList([self._block() for _ in range(cfg.depth)])
        self.global_blocks = nn.ModuleList([self._block() for _ in range(cfg.depth)])
        self.register_buffer(
            "_resnet_mean", torch.tensor(IMAGENET_MEAN).view(1, 1, 3, 1, 1), persistent=False
        )
        self.register_buffer("_resnet_std", torch.tensor(IMAGENET_STD).view(1, 1, 3, 1, 1), persistent=False)
        self._checkpointing = False

    def _block(self) -> Block:
        c = self.cfg
        return Block(
            c.embed_dim,
            c.num_heads,
            mlp_ratio=c.mlp_ratio,
            qkv_bias=c.qkv_bias,
            proj_bias=c.proj_bias,
            ffn_bias=c.ffn_bias,
            init_values=c.init_values,
            qk_norm=c.qk_norm,
            norm_eps=1e-5,
            rope=self.rope,
        )

    @property
    def gradient_checkpointing(self) -> bool:
        """Whether blocks are recomputed in backward (applies to the DINOv2 embedder too)."""
        return self._checkpointing

    @gradient_checkpointing.setter
    def gradient_checkpointing(self, enabled: bool) -> None:
        self._checkpointing = bool(enabled)
        self.patch_embed.gradient_checkpointing = bool(enabled)

    def _run(self, block: nn.Module, x: Tensor, positions: Tensor) -> Tensor:
        if self._checkpointing and torch.is_grad_enabled():
            return checkpoint(block, x, positions, use_reentrant=False)
        return block(x, positions)

    def embed(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """Tokens ``(B*S, P, dim)`` with camera/register tokens prepended, and positions ``(1, P, 2)``."""
        batch, frames, _, height, width = images.shape
        patch = self.cfg.patch_size
        if height % patch or width % patch:
            raise DataError(f"image size {height}x{width} is not a multiple of the patch size {patch}")
        images = (images - self._resnet_mean) / self._resnet_std
        patches = self.patch_embed(images.reshape(batch * frames, *images.shape[2:]))
        camera = _first_and_rest(self.camera_token, batch, frames)
        registers = _first_and_rest(self.register_token, batch, frames)
        tokens = torch.cat([camera, registers, patches], dim=1)
        positions = patch_positions(height // patch, width // patch, self.patch_start_idx, images.device)
        return tokens, positions[None]

    def forward(
        self, images: Tensor, keep_layers: Collection[int] | None = None
    ) -> tuple[list[Tensor | None], int]:
        """``images (B, S, 3, H, W)`` -> (``depth`` entries ``(B, S, P, 2*dim)``, ``patch_start_idx``).

        ``keep_layers`` (layer numbers, negative ones count from the end) limits which outputs are
        stored; the others are ``None``. ``None`` keeps every layer.
        """
        depth = self.cfg.depth
        keep = self._keep_set(keep_layers)
        batch, frames = images.shape[:2]
        tokens, positions = self.embed(images)
        num_tokens, dim = tokens.shape[1:]
        global_positions = positions.repeat(1, frames, 1)
        size = self.cfg.aa_block_size
        outputs: list[Tensor | None] = [None] * depth
        for step in range(depth // size):
            layers = range(step * size, (step + 1) * size)
            kept: dict[str, list[Tensor]] = {}
            for kind in self.cfg.aa_order:
                if kind == "frame":
                    tokens = tokens.reshape(batch * frames, num_tokens, dim)
                    blocks, kind_positions = self.frame_blocks, positions
                else:
                    tokens = tokens.reshape(batch, frames * num_tokens, dim)
                    blocks, kind_positions = self.global_blocks, global_positions
                kept[kind] = []
                for layer in layers:
                    tokens = self._run(blocks[layer], tokens, kind_positions)
                    if layer in keep:  # an unkept output is freed by the next block
                        kept[kind].append(tokens.reshape(batch, frames, num_tokens, dim))
            # no loop variable may outlive the step: it would pin a (B, S, P, dim) tensor
            for j, layer in enumerate(layer for layer in layers if layer in keep):
                outputs[layer] = torch.cat([kept["frame"][j], kept["global"][j]], dim=-1)
        return outputs, self.patch_start_idx

    def _keep_set(self, keep_layers: Collection[int] | None) -> set[int]:
        depth = self.cfg.depth
        if keep_layers is None:
            return set(range(depth))
        keep = set()
        for layer in keep_layers:
            if not -depth <= int(layer) < depth:
                raise ConfigError(
                    f"aggregator keep_layers entry {layer} is out of range for depth {depth} "
                    f"(expected -{depth} .. {depth - 1})"
                )
            keep.add(int(layer) % depth)
        return keep
