"""The VGGT-compatible network: aggregator plus optional camera, point, depth and track heads."""

from __future__ import annotations

import contextlib
from collections.abc import Collection

import torch
from torch import Tensor, nn

from gpa_adapt.backbone.aggregator import Aggregator
from gpa_adapt.backbone.camera_head import CameraHead
from gpa_adapt.backbone.config import VGGTConfig
from gpa_adapt.backbone.dpt import DPTHead
from gpa_adapt.backbone.track_head import TrackHead
from gpa_adapt.errors import ConfigError, DataError

__all__ = ["VGGT", "build_vggt"]


def _autocast_off(device: torch.device):
    """Context that disables autocast on ``device`` so the heads run in float32."""
    return torch.autocast(device_type=device.type, enabled=False)


def _no_weight_cache(device: torch.device):
    """Without grad, the same autocast but without its weight-cast cache (same values).

    Autocast keeps a low-precision copy of every weight that requires grad until the outermost
    autocast context exits; each aggregator weight is used once per forward, so without grad the
    cache only costs memory (2 bytes per parameter: about 1.8 GB for VGGT-1B in bf16).
    """
    kind = device.type
    if torch.is_grad_enabled() or not torch.is_autocast_enabled(kind):
        return contextlib.nullcontext()
    return torch.autocast(kind, dtype=torch.get_autocast_dtype(kind), cache_enabled=False)


class VGGT(nn.Module):
    """Feed-forward multi-view geometry network with the reference's state-dict layout.

    ``forward(images, query_points=None)`` returns a dict with ``pose_enc (B, S, 9)``,
    ``pose_enc_list``, ``depth (B, S, H, W, 1)``, ``depth_conf (B, S, H, W)``,
    ``world_points (B, S, H, W, 3)``, ``world_points_conf``, with query points ``track (B, S, N, 2)``,
    ``vis``, ``conf``, and in eval mode ``images``. Absent heads give no keys. An aggregator whose
    parameters are all frozen runs without autograd (same values, no graph kept for it). The
    aggregator stores only the layers the heads read (:meth:`head_layers`): 4 of VGGT-1B's 24, which
    at S = 100 frames of 154x518 is about 6.7 GB of fp32 tokens never kept.
    """

    def __init__(self, config: VGGTConfig) -> None:
        super().__init__()
        self.config = config
        dim_in = 2 * config.aggregator.embed_dim
        for name in ("camera_head", "depth_head", "point_head"):
            head_cfg = getattr(config, name)
            if head_cfg is not None and head_cfg.dim_in != dim_in:
                raise ConfigError(
                    f"{name}.dim_in is {head_cfg.dim_in} but the aggregator tokens have {dim_in}"
                )
        self.aggregator = Aggregator(config.aggregator)
        self.camera_head = CameraHead(config.camera_head) if config.camera_head is not None else None
        self.point_head = DPTHead(config.point_head) if config.point_head is not None else None
        self.depth_head = DPTHead(config.depth_head) if config.depth_head is not None else None
        self.track_head = TrackHead(config.track_head, dim_in) if config.track_head is not None else None

    @staticmethod
    def _batched(images: Tensor) -> Tensor:
        if images.ndim == 4:
            images = images[None]
        if images.ndim != 5 or images.shape[2] != 3:
            raise DataError(
                f"images must be (B, S, 3, H, W) or (S, 3, H, W), got shape {tuple(images.shape)}"
            )
        return images

    def head_layers(self) -> tuple[int, ...]:
        """Sorted aggregator layer numbers the attached heads read (:meth:`VGGTConfig.head_layers`).

        The camera head reads the last layer; each DPT head (depth, point, the track head's feature
        extractor) its ``intermediate_layer_idx``. No heads: ``()``.
        """
        return self.config.head_layers()

    def forward_features(
        self, images: Tensor, keep_layers: Collection[int] | None = None
    ) -> tuple[list[Tensor | None], int]:
        """Aggregator tokens: one ``(B, S, P, 2*dim)`` entry per layer and ``patch_start_idx``.

        Every layer by default; with ``keep_layers`` (e.g. :meth:`head_layers`) only those are stored
        and the others are ``None`` (same list length, same values for the kept layers).
        """
        return self.aggregator(self._batched(images), keep_layers)

    def forward(self, images: Tensor, query_points: Tensor | None = None) -> dict[str, Tensor | list[Tensor]]:
        """Run the aggregator and every present head; ``query_points (B, N, 2)`` or ``(N, 2)`` pixels."""
        images = self._batched(images)
        frozen = not any(p.requires_grad for p in self.aggregator.parameters())
        # a frozen backbone builds no graph; without grad, autocast caches no weight copies
        with torch.no_grad() if frozen else contextlib.nullcontext(), _no_weight_cache(images.device):
            tokens_list, patch_start_idx = self.aggregator(images, self.head_layers())
        predictions: dict[str, Tensor | list[Tensor]] = {}
        with _autocast_off(images.device):
            heads_input = [None if t is None else t.float() for t in tokens_list]
            if self.camera_head is not None:
                pose_enc_list = self.camera_head(heads_input)
                predictions["pose_enc"] = pose_enc_list[-1]
                predictions["pose_enc_list"] = pose_enc_list
            if self.depth_head is not None:
                depth, depth_conf = self.depth_head(heads_input, images.float(), patch_start_idx)
                predictions["depth"] = depth
                predictions["depth_conf"] = depth_conf
            if self.point_head is not None:
                points, points_conf = self.point_head(heads_input, images.float(), patch_start_idx)
                predictions["world_points"] = points
                predictions["world_points_conf"] = points_conf
        if self.track_head is not None and query_points is not None:
            track_list, vis, conf = self.track_head(tokens_list, images, patch_start_idx, query_points)
            predictions["track"] = track_list[-1]
            predictions["vis"] = vis
            predictions["conf"] = conf
        if not self.training:
            predictions["images"] = images
        return predictions


def build_vggt(config: VGGTConfig) -> VGGT:
    """A randomly initialised :class:`VGGT` built from ``config`` (load weights separately)."""
    return VGGT(config)
