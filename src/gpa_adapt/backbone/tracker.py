"""Iterative point tracker of the VGGT track head (correlation pyramid + update transformer).

Input: the feature maps ``(B, S, C, h, w)`` of the track head's DPT extractor (``h, w`` = image
size / stride) and query pixels in frame 0. Every track starts at its query position in all frames
and is refined for a few iterations: each samples a local correlation window on a feature pyramid,
encodes the motion since frame 0, and lets a transformer over frames (time) and over tracks
(space, through a small set of learned virtual tracks) predict coordinate and feature updates.
Frame 0 is pinned to the query. State-dict names follow the VGGT checkpoint (``virual_tracks`` is
the checkpoint's spelling).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gpa_adapt.backbone.config import TrackerConfig
from gpa_adapt.errors import ConfigError

__all__ = [
    "Tracker",
    "UpdateFormer",
    "flow_embedding",
    "grid_position_embedding",
    "sample_bilinear",
    "sincos_axis_table",
]

_LN_EPS = 1e-5
_POS_EMBED_BASE = 10000.0
_FLOW_EMBED_SCALE = 1000.0


def _grid_sample_pixels(fmap: Tensor, xy: Tensor, padding_mode: str) -> Tensor:
    """Bilinear samples of ``fmap (M, C, H, W)`` at pixels ``xy (M, P, 2)``, channels first: ``(M, C, P)``."""
    height, width = fmap.shape[-2:]
    scale = xy.new_tensor([2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)])
    grid = (xy * scale - 1.0).to(fmap.dtype)
    out = F.grid_sample(fmap, grid[:, :, None], padding_mode=padding_mode, align_corners=True)
    return out[..., 0]


def sample_bilinear(fmap: Tensor, xy: Tensor, padding_mode: str) -> Tensor:
    """Bilinear samples of ``fmap (M, C, H, W)`` at pixel coordinates ``xy (M, P, 2)`` -> ``(M, P, C)``.

    Pixel ``(x, y)`` is column ``x``, row ``y``; corner pixels sit exactly at ``0`` and ``W-1`` /
    ``H-1`` (``align_corners=True``), the tracker's sampling convention. ``padding_mode`` is
    ``"border"`` or ``"zeros"`` as for ``grid_sample``.
    """
    return _grid_sample_pixels(fmap, xy, padding_mode).transpose(1, 2)


def sincos_axis_table(length: int, channels: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``[sin(i ω_m), cos(i ω_m)]`` for grid index ``i = 0..length-1``, ``ω_m = 10000^(-m/(channels/2))``.

    Returns ``(length, channels)``; computed in float64 then cast (one axis of the fixed 2-D embedding).
    """
    freqs = torch.arange(channels // 2, dtype=torch.float64, device=device) / (channels / 2.0)
    omega = _POS_EMBED_BASE**-freqs
    angles = torch.arange(length, dtype=torch.float64, device=device)[:, None] * omega[None]
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=1).to(dtype)


def _interp_table(table: Tensor, pos: Tensor) -> Tensor:
    """Linear interpolation of ``table (L, C)`` at ``pos (...)`` clamped to ``[0, L-1]`` -> ``(..., C)``."""
    pos = pos.clamp(0, table.shape[0] - 1).to(table.dtype)
    lo = pos.floor().clamp(max=max(table.shape[0] - 2, 0)).long()
    hi = (lo + 1).clamp(max=table.shape[0] - 1)
    frac = (pos - lo.to(pos.dtype))[..., None]
    return table[lo] * (1.0 - frac) + table[hi] * frac


def grid_position_embedding(xy: Tensor, channels: int, height: int, width: int) -> Tensor:
    """Fixed 2-D sin-cos embedding of a ``height x width`` grid sampled at ``xy (..., 2)`` -> ``(..., D)``.

    The first half of the channels encodes the column index, the second half the row index. Bilinear
    sampling with border padding of a map whose halves each depend on one axis only reduces exactly to
    linear interpolation along that axis, so only the two 1-D tables are built.
    """
    half = channels // 2
    cols = sincos_axis_table(width, half, torch.float32, xy.device)
    rows = sincos_axis_table(height, half, torch.float32, xy.device)
    return torch.cat([_interp_table(cols, xy[..., 0]), _interp_table(rows, xy[..., 1])], dim=-1)


def flow_embedding(flow: Tensor, channels_per_axis: int, max_scale: float) -> Tensor:
    """Sinusoidal motion code ``(..., 2) -> (..., 2*channels_per_axis + 4)``.

    Per axis, channel ``2m`` is ``sin(f a_m)`` and ``2m+1`` is ``cos(f a_m)`` with
    ``a_m = 2m * 1000 / channels_per_axis``; x-code, then y-code, then ``flow / max_scale`` twice.
    """
    freqs = torch.arange(0, channels_per_axis, 2, dtype=flow.dtype, device=flow.device)
    freqs = freqs * (_FLOW_EMBED_SCALE / channels_per_axis)
    angles = flow[..., None] * freqs  # (..., 2, channels_per_axis / 2)
    code = torch.stack([torch.sin(angles), torch.cos(angles)], dim=-1).flatten(-3)
    scaled = flow / max_scale
    return torch.cat([code, scaled, scaled], dim=-1)


class _Mlp(nn.Module):
    """``fc2(GELU(fc1(x)))``."""

    def __init__(self, dim_in: int, hidden: int, dim_out: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim_in, hidden)
        self.fc2 = nn.Linear(hidden, dim_out)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class _SelfAttnBlock(nn.Module):
    """Self-attention block whose residual starts from the *normalised* input (checkpoint quirk)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=_LN_EPS)
        self.norm2 = nn.LayerNorm(dim, eps=_LN_EPS)
        self.attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.mlp = _Mlp(dim, int(dim * mlp_ratio), dim)

    def forward(self, x: Tensor) -> Tensor:
        """``(M, L, D) -> (M, L, D)``."""
        x = self.norm1(x)
        x = x + self.attn(x, x, x, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))


class _CrossAttnBlock(nn.Module):
    """Cross-attention block (queries ``x``, keys/values ``context``), residual on the normalised ``x``."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=_LN_EPS)
        self.norm_context = nn.LayerNorm(dim, eps=_LN_EPS)
        self.norm2 = nn.LayerNorm(dim, eps=_LN_EPS)
        self.cross_attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.mlp = _Mlp(dim, int(dim * mlp_ratio), dim)

    def forward(self, x: Tensor, context: Tensor) -> Tensor:
        """``x (M, Lq, D)``, ``context (M, Lk, D) -> (M, Lq, D)``."""
        x = self.norm1(x)
        context = self.norm_context(context)
        x = x + self.cross_attn(x, context, context, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))


class UpdateFormer(nn.Module):
    """Alternating time / space transformer that predicts per-track, per-frame updates.

    Space attention goes through ``num_virtual_tracks`` learned tokens: virtual tracks read the real
    tracks, attend among themselves, and the real tracks read them back (cost linear in the tracks).
    """

    def __init__(
        self,
        input_dim: int,
        hidden_size: int,
        output_dim: int,
        depth: int,
        num_heads: int,
        mlp_ratio: float,
        num_virtual_tracks: int,
        use_space_attention: bool,
    ) -> None:
        super().__init__()
        self.num_virtual_tracks = num_virtual_tracks
        self.virual_tracks = nn.Parameter(torch.zeros(1, num_virtual_tracks, 1, hidden_size))
        self.input_norm = nn.LayerNorm(input_dim, eps=_LN_EPS)
        self.input_transform = nn.Linear(input_dim, hidden_size)
        self.output_norm = nn.LayerNorm(hidden_size, eps=_LN_EPS)
        self.flow_head = nn.Linear(hidden_size, output_dim)
        space_depth = depth if use_space_attention else 0

        def blocks(kind: type[nn.Module], count: int) -> nn.ModuleList:
            return nn.ModuleList([kind(hidden_size, num_heads, mlp_ratio) for _ in range(count)])

        self.time_blocks = blocks(_SelfAttnBlock, depth)
        self.space_virtual_blocks = blocks(_SelfAttnBlock, space_depth)
        self.space_point2virtual_blocks = blocks(_CrossAttnBlock, space_depth)
        self.space_virtual2point_blocks = blocks(_CrossAttnBlock, space_depth)

    def forward(self, x: Tensor) -> Tensor:
        """``x (B, N, S, input_dim) -> (B, N, S, output_dim)``."""
        batch, num_tracks, frames, _ = x.shape
        tokens = self.input_transform(self.input_norm(x))
        init_tokens = tokens
        virtual = self.virual_tracks.expand(batch, -1, frames, -1).to(tokens.dtype)
        tokens = torch.cat([tokens, virtual], dim=1)
        total, dim = tokens.shape[1], tokens.shape[-1]
        for i, time_block in enumerate(self.time_blocks):
            tokens = time_block(tokens.reshape(batch * total, frames, dim)).reshape(batch, total, frames, dim)
            if i < len(self.space_virtual_blocks):
                space = tokens.permute(0, 2, 1, 3).reshape(batch * frames, total, dim)
                points, virtual = space[:, :num_tracks], space[:, num_tracks:]
                virtual = self.space_virtual2point_blocks[i](virtual, points)
                virtual = self.space_virtual_blocks[i](virtual)
                points = self.space_point2virtual_blocks[i](points, virtual)
                space = torch.cat([points, virtual], dim=1)
                tokens = space.reshape(batch, frames, total, dim).permute(0, 2, 1, 3)
        tokens = tokens[:, :num_tracks] + init_tokens
        return self.flow_head(self.output_norm(tokens))


class Tracker(nn.Module):
    """Iterative refinement of query tracks on dense feature maps.

    ``forward(query_points (B, N, 2) in image pixels, fmaps (B, S, C, h, w), iters)`` returns
    ``(track_list, vis, conf)``: one ``(B, S, N, 2)`` track tensor per iteration in image pixels,
    visibility ``(B, S, N)`` and confidence ``(B, S, N)`` in ``(0, 1)`` (``conf`` is ``None`` when the
    config does not predict it).
    """

    def __init__(self, cfg: TrackerConfig) -> None:
        super().__init__()
        if cfg.latent_dim % 4 or cfg.corr_radius < 0 or cfg.corr_levels < 1:
            raise ConfigError(
                "tracker needs latent_dim divisible by 4, corr_radius >= 0 and corr_levels >= 1; got "
                f"latent_dim {cfg.latent_dim}, corr_radius {cfg.corr_radius}, corr_levels {cfg.corr_levels}"
            )
        if cfg.hidden_size % cfg.num_heads:
            raise ConfigError(
                f"tracker hidden_size {cfg.hidden_size} is not divisible by num_heads {cfg.num_heads}"
            )
        self.cfg = cfg
        latent = cfg.latent_dim
        self.flow_channels_per_axis = latent // 2
        self.input_dim = 2 * self.flow_channels_per_axis + 4 + 2 * latent
        window = (2 * cfg.corr_radius + 1) ** 2
        self.query_ref_token = nn.Parameter(torch.zeros(1, 2, self.input_dim))
        self.corr_mlp = _Mlp(cfg.corr_levels * window, cfg.hidden_size, latent)
        self.updateformer = UpdateFormer(
            input_dim=self.input_dim,
            hidden_size=cfg.hidden_size,
            output_dim=2 + latent,
            depth=cfg.depth,
            num_heads=cfg.num_heads,
            mlp_ratio=cfg.mlp_ratio,
            num_virtual_tracks=cfg.num_virtual_tracks,
            use_space_attention=cfg.use_spaceatt,
        )
        self.fmap_norm = nn.LayerNorm(latent, eps=_LN_EPS)
        self.ffeat_norm = nn.GroupNorm(1, latent)
        self.ffeat_updater = nn.Sequential(nn.Linear(latent, latent), nn.GELU())
        self.vis_predictor = nn.Sequential(nn.Linear(latent, 1))
        self.conf_predictor = nn.Sequential(nn.Linear(latent, 1)) if cfg.predict_conf else None
        offsets = torch.linspace(-cfg.corr_radius, cfg.corr_radius, 2 * cfg.corr_radius + 1)
        d_first, d_second = torch.meshgrid(offsets, offsets, indexing="ij")
        # Reference quirk: the grid is built as (row, col) offsets but added to (x, y).
        window_offsets = torch.stack([d_first, d_second], dim=-1).reshape(-1, 2)
        self.register_buffer("window_offsets", window_offsets, persistent=False)

    def forward(
        self, query_points: Tensor, fmaps: Tensor, iters: int = 4
    ) -> tuple[list[Tensor], Tensor, Tensor | None]:
        """Track ``query_points (B, N, 2)`` (input pixels, frame 0) through ``fmaps (B, S, C, h, w)``."""
        batch, frames, channels, height, width = fmaps.shape
        num_tracks = query_points.shape[1]
        stride = self.cfg.stride
        fmaps = self.fmap_norm(fmaps.permute(0, 1, 3, 4, 2)).permute(0, 1, 4, 2, 3)
        pyramid = self._pyramid(fmaps.reshape(batch * frames, channels, height, width))

        query = query_points / stride  # (B, N, 2) in feature-map pixels
        query_feat = sample_bilinear(fmaps[:, 0], query, "border")  # (B, N, C)
        track_feats = query_feat[:, None].expand(batch, frames, num_tracks, channels)
        coords = query[:, None].expand(batch, frames, num_tracks, 2)

        static = grid_position_embedding(query, self.input_dim, height, width)[:, None]  # (B, 1, N, D)
        ref = self.query_ref_token
        ref_per_frame = torch.cat([ref[:, :1], ref[:, 1:].expand(-1, frames - 1, -1)], dim=1)[:, :, None]
        static = static + ref_per_frame  # (B, S, N, D)

        track_list = []
        for _ in range(iters):
            corr = self._correlate(pyramid, track_feats, coords)  # (B, S, N, L*K)
            flow = flow_embedding(coords - coords[:, :1], self.flow_channels_per_axis, self.cfg.max_scale)
            x = torch.cat([flow, self.corr_mlp(corr), track_feats], dim=-1) + static
            delta = self.updateformer(x.transpose(1, 2)).transpose(1, 2)  # (B, S, N, 2 + C)
            delta_feats = self.ffeat_norm(delta[..., 2:].reshape(-1, channels))
            track_feats = track_feats + self.ffeat_updater(delta_feats).reshape(track_feats.shape)
            coords = coords + delta[..., :2]
            coords = torch.cat([query[:, None], coords[:, 1:]], dim=1)
            track_list.append(coords * stride)

        vis = torch.sigmoid(self.vis_predictor(track_feats)[..., 0])
        conf = None
        if self.conf_predictor is not None:
            conf = torch.sigmoid(self.conf_predictor(track_feats)[..., 0])
        return track_list, vis, conf

    def _pyramid(self, fmap: Tensor) -> list[Tensor]:
        """Level 0 is ``fmap (M, C, h, w)``; each next level a 2x2 average pool of the previous one."""
        levels = [fmap]
        for _ in range(self.cfg.corr_levels - 1):
            levels.append(F.avg_pool2d(levels[-1], kernel_size=2, stride=2))
        return levels

    def _correlate(self, pyramid: list[Tensor], track_feats: Tensor, coords: Tensor) -> Tensor:
        """Windowed correlation ``(B, S, N, levels * (2r+1)^2)``, zero outside the maps.

        Sampling is linear, so sampling the feature map and taking the dot product equals sampling the
        full correlation volume; only the window is ever touched.
        """
        batch, frames, num_tracks, channels = track_feats.shape
        window = self.window_offsets.to(coords.dtype)
        feats = track_feats.reshape(batch * frames, num_tracks, channels)
        centres = coords.reshape(batch * frames, num_tracks, 1, 2)
        out = []
        for level, fmap in enumerate(pyramid):
            points = (centres / 2**level + window).reshape(batch * frames, -1, 2)
            sampled = _grid_sample_pixels(fmap, points, "zeros")
            sampled = sampled.reshape(batch * frames, channels, num_tracks, -1)
            out.append(torch.einsum("mcnk,mnc->mnk", sampled, feats))
        corr = torch.cat(out, dim=-1) / math.sqrt(channels)
        return corr.reshape(batch, frames, num_tracks, -1)
