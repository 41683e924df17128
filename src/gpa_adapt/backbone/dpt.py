"""DPT dense prediction head (depth, 3-D points, or track features).

Reads four intermediate aggregator outputs, projects their patch tokens to feature maps at four
scales, fuses them coarse-to-fine (RefineNet style) and predicts a per-pixel value plus a
confidence, or returns the fused feature map when ``feature_only`` (the track head's extractor).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gpa_adapt.backbone.config import DPTHeadConfig
from gpa_adapt.errors import ConfigError

__all__ = ["DPTHead", "FeatureFusionBlock", "ResidualConvUnit", "require_layer", "uv_position_embedding"]

_HIDDEN_OUT_CHANNELS = 32


def require_layer(tokens_list: Sequence[Tensor | None], layer: int, reader: str) -> Tensor:
    """Entry ``layer`` of an aggregator output list; a clear error if it was not kept (``None``)."""
    if not -len(tokens_list) <= layer < len(tokens_list):
        raise ConfigError(
            f"{reader} reads aggregator layer {layer}, but the aggregator has {len(tokens_list)} layers"
        )
    tokens = tokens_list[layer]
    if tokens is None:
        raise ConfigError(
            f"{reader} reads aggregator layer {layer}, which was not kept; include it in keep_layers "
            "(VGGT.head_layers() lists the layers the attached heads read)"
        )
    return tokens


class ResidualConvUnit(nn.Module):
    """``conv2(ReLU(conv1(ReLU(x)))) + ReLU(x)``: the skip carries the rectified input (reference quirk)."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, kernel_size=3, padding=1, bias=True)
        self.conv2 = nn.Conv2d(features, features, kernel_size=3, padding=1, bias=True)

    def forward(self, x: Tensor) -> Tensor:
        x = F.relu(x)
        return self.conv2(F.relu(self.conv1(x))) + x


class FeatureFusionBlock(nn.Module):
    """Adds a refined lateral input, refines, upsamples (bilinear, align_corners), mixes by 1x1 conv."""

    def __init__(self, features: int, has_lateral: bool = True) -> None:
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, kernel_size=1, bias=True)
        if has_lateral:
            self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)
        self.has_lateral = has_lateral

    def forward(
        self, x: Tensor, lateral: Tensor | None = None, size: tuple[int, int] | None = None
    ) -> Tensor:
        if lateral is not None:
            if not self.has_lateral:
                raise ValueError("this fusion block was built without a lateral input")
            x = x + self.resConfUnit1(lateral)
        x = self.resConfUnit2(x)
        if size is None:
            x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
        else:
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


def _sincos_1d(dim: int, pos: Tensor, base: float = 100.0) -> Tensor:
    """``[sin(p w_m), cos(p w_m)]``, ``w_m = base^(-m/(dim/2))``; computed in float64, returned float32."""
    omega = torch.arange(dim // 2, dtype=torch.float64, device=pos.device) / (dim / 2.0)
    omega = 1.0 / base**omega
    angles = pos.reshape(-1).to(torch.float64)[:, None] * omega[None, :]
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=1).float()


def uv_position_embedding(
    channels: int, height: int, width: int, aspect_ratio: float, dtype: torch.dtype, device: torch.device
) -> Tensor:
    """Sinusoidal embedding of a normalised uv grid, ``(1, channels, height, width)``.

    ``u`` spans ``±sx (w-1)/w`` and ``v`` spans ``±sy (h-1)/h`` with ``(sx, sy) = (a, 1)/sqrt(a²+1)``;
    the first half of the channels encodes ``u``, the second half ``v``.
    """
    diag = math.sqrt(aspect_ratio**2 + 1.0)
    span_x, span_y = aspect_ratio / diag, 1.0 / diag
    u = torch.linspace(
        -span_x * (width - 1) / width, span_x * (width - 1) / width, width, dtype=dtype, device=device
    )
    v = torch.linspace(
        -span_y * (height - 1) / height, span_y * (height - 1) / height, height, dtype=dtype, device=device
    )
    # separable: the u half depends on the column only, the v half on the row only, so the sines
    # are taken of width + height values instead of width * height (same values, bit for bit)
    emb_u = _sincos_1d(channels // 2, u).T[:, None, :].expand(-1, height, -1)  # (C/2, H, W)
    emb_v = _sincos_1d(channels // 2, v).T[:, :, None].expand(-1, -1, width)
    return torch.cat([emb_u, emb_v], dim=0)[None]


def _activate_value(x: Tensor, name: str) -> Tensor:
    if name == "exp":
        return torch.exp(x)
    if name == "inv_log":
        return torch.sign(x) * (torch.exp(torch.abs(x)) - 1.0)
    if name == "expp1":
        return torch.exp(x) + 1.0
    if name == "relu":
        return F.relu(x)
    if name == "sigmoid":
        return torch.sigmoid(x)
    if name == "linear":
        return x
    if name == "norm":
        return x / x.norm(dim=-1, keepdim=True)
    raise ConfigError(
        f"unknown DPT activation {name!r}; expected exp, inv_log, expp1, relu, sigmoid, linear or norm"
    )


_ACTIVATIONS = ("exp", "inv_log", "expp1", "relu", "sigmoid", "linear", "norm")


class _Scratch(nn.Module):
    """Container whose attribute names match the checkpoint (``scratch.layer1_rn`` ...)."""

    def __init__(self, cfg: DPTHeadConfig) -> None:
        super().__init__()
        feats = cfg.features
        for k, channels in enumerate(cfg.out_channels, start=1):
            self.add_module(f"layer{k}_rn", nn.Conv2d(channels, feats, kernel_size=3, padding=1, bias=False))
        for k in range(1, 5):
            self.add_module(f"refinenet{k}", FeatureFusionBlock(feats, has_lateral=k != 4))
        conv1_out = feats if cfg.feature_only else feats // 2
        self.output_conv1 = nn.Conv2d(feats, conv1_out, kernel_size=3, padding=1)
        if not cfg.feature_only:
            self.output_conv2 = nn.Sequential(
                nn.Conv2d(conv1_out, _HIDDEN_OUT_CHANNELS, kernel_size=3, padding=1),
                nn.ReLU(),
                nn.Conv2d(_HIDDEN_OUT_CHANNELS, cfg.output_dim, kernel_size=1),
            )


class DPTHead(nn.Module):
    """DPT head on four aggregator taps.

    ``forward(aggregated_tokens_list, images (B, S, 3, H, W), patch_start_idx)`` returns
    ``(value (B, S, H, W, output_dim-1), conf (B, S, H, W))``, or, when ``cfg.feature_only``,
    the feature map ``(B, S, features, H/down_ratio, W/down_ratio)``.
    """

    def __init__(self, cfg: DPTHeadConfig) -> None:
        super().__init__()
        if len(cfg.out_channels) != 4 or len(cfg.intermediate_layer_idx) != 4:
            raise ConfigError(
                f"DPT head needs 4 out_channels and 4 intermediate_layer_idx, got {cfg.out_channels} "
                f"and {cfg.intermediate_layer_idx}"
            )
        if not cfg.feature_only:
            for name in (cfg.activation, cfg.conf_activation):
                if name not in _ACTIVATIONS:
                    raise ConfigError(f"unknown DPT activation {name!r}; expected one of {_ACTIVATIONS}")
        self.cfg = cfg
        oc = cfg.out_channels
        self.norm = nn.LayerNorm(cfg.dim_in, eps=1e-5)
        self.projects = nn.ModuleList([nn.Conv2d(cfg.dim_in, c, kernel_size=1) for c in oc])
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(oc[0], oc[0], kernel_size=4, stride=4),
                nn.ConvTranspose2d(oc[1], oc[1], kernel_size=2, stride=2),
                nn.Identity(),
                nn.Conv2d(oc[3], oc[3], kernel_size=3, stride=2, padding=1),
            ]
        )
        self.scratch = _Scratch(cfg)

    def forward(
        self,
        aggregated_tokens_list: Sequence[Tensor | None],
        images: Tensor,
        patch_start_idx: int,
        frames_chunk_size: int | None = None,
    ) -> Tensor | tuple[Tensor, Tensor]:
        """Run the head frame-chunk by frame-chunk (chunking does not change the result).

        ``aggregated_tokens_list`` is indexed by layer number; only the ``intermediate_layer_idx``
        entries are read (the others may be ``None``).
        """
        for layer_idx in self.cfg.intermediate_layer_idx:
            require_layer(aggregated_tokens_list, layer_idx, "DPT head")
        num_frames = images.shape[1]
        chunk = self.cfg.frames_chunk_size if frames_chunk_size is None else frames_chunk_size
        if not chunk or chunk >= num_frames:
            return self._forward_frames(aggregated_tokens_list, images, patch_start_idx, 0, num_frames)
        parts = [
            self._forward_frames(
                aggregated_tokens_list, images, patch_start_idx, s, min(s + chunk, num_frames)
            )
            for s in range(0, num_frames, chunk)
        ]
        if self.cfg.feature_only:
            return torch.cat(parts, dim=1)
        return torch.cat([p[0] for p in parts], dim=1), torch.cat([p[1] for p in parts], dim=1)

    def _forward_frames(
        self,
        tokens_list: Sequence[Tensor | None],
        images: Tensor,
        patch_start_idx: int,
        start: int,
        end: int,
    ) -> Tensor | tuple[Tensor, Tensor]:
        batch, height, width = images.shape[0], images.shape[-2], images.shape[-1]
        frames = end - start
        patch = self.cfg.patch_size
        grid_h, grid_w = height // patch, width // patch
        aspect = width / height

        maps = []
        for k, layer_idx in enumerate(self.cfg.intermediate_layer_idx):
            tokens = require_layer(tokens_list, layer_idx, "DPT head")[:, start:end, patch_start_idx:]
            tokens = self.norm(tokens.reshape(batch * frames, tokens.shape[-2], tokens.shape[-1]))
            x = tokens.permute(0, 2, 1).reshape(batch * frames, tokens.shape[-1], grid_h, grid_w)
            x = self.projects[k](x)
            if self.cfg.pos_embed:
                x = self._add_pos_embed(x, aspect)
            maps.append(self.resize_layers[k](x))

        fused = self._fuse(maps)
        out_h, out_w = grid_h * patch // self.cfg.down_ratio, grid_w * patch // self.cfg.down_ratio
        fused = F.interpolate(fused, size=(out_h, out_w), mode="bilinear", align_corners=True)
        if self.cfg.pos_embed:
            fused = self._add_pos_embed(fused, aspect)
        if self.cfg.feature_only:
            return fused.reshape(batch, frames, *fused.shape[1:])

        out = self.scratch.output_conv2(fused)
        out = out.permute(0, 2, 3, 1).reshape(batch, frames, out_h, out_w, out.shape[1])
        value = _activate_value(out[..., :-1], self.cfg.activation)
        conf = _activate_value(out[..., -1], self.cfg.conf_activation)
        return value, conf

    def _fuse(self, maps: list[Tensor]) -> Tensor:
        s = self.scratch
        r1, r2, r3, r4 = (
            s.layer1_rn(maps[0]),
            s.layer2_rn(maps[1]),
            s.layer3_rn(maps[2]),
            s.layer4_rn(maps[3]),
        )
        x = s.refinenet4(r4, size=r3.shape[2:])
        x = s.refinenet3(x, r3, size=r2.shape[2:])
        x = s.refinenet2(x, r2, size=r1.shape[2:])
        x = s.refinenet1(x, r1)
        return s.output_conv1(x)

    @staticmethod
    def _add_pos_embed(x: Tensor, aspect_ratio: float, ratio: float = 0.1) -> Tensor:
        emb = uv_position_embedding(x.shape[1], x.shape[2], x.shape[3], aspect_ratio, x.dtype, x.device)
        return x + ratio * emb.to(x.dtype)
