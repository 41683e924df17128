"""VGGT track head: a feature-only DPT head followed by the iterative point tracker.

Only used when query points are given; GPA training does not need it, but a strict load of the full
VGGT checkpoint expects its parameters (``track_head.feature_extractor.*``, ``track_head.tracker.*``).
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

from gpa_adapt.backbone.config import TrackHeadConfig
from gpa_adapt.backbone.dpt import DPTHead
from gpa_adapt.backbone.tracker import Tracker
from gpa_adapt.errors import ConfigError, DataError

__all__ = ["TrackHead"]


class TrackHead(nn.Module):
    """Tracks query pixels of frame 0 through every frame of a sequence.

    ``dim_in`` is the width of the aggregator tokens (``2 * embed_dim``); it must match the feature
    extractor's ``dim_in``. The feature extractor runs under whatever autocast the caller set.
    """

    def __init__(self, cfg: TrackHeadConfig, dim_in: int) -> None:
        super().__init__()
        fe_cfg = cfg.feature_extractor
        if not fe_cfg.feature_only:
            raise ConfigError(
                "track_head.feature_extractor.feature_only must be true (the tracker needs features)"
            )
        if fe_cfg.dim_in != dim_in:
            raise ConfigError(
                f"track_head.feature_extractor.dim_in is {fe_cfg.dim_in}, "
                f"but the aggregator tokens have {dim_in} channels"
            )
        if fe_cfg.features != cfg.tracker.latent_dim:
            raise ConfigError(
                f"track_head.feature_extractor.features ({fe_cfg.features}) must equal "
                f"track_head.tracker.latent_dim ({cfg.tracker.latent_dim})"
            )
        if fe_cfg.down_ratio != cfg.tracker.stride:
            raise ConfigError(
                f"track_head.feature_extractor.down_ratio ({fe_cfg.down_ratio}) must equal "
                f"track_head.tracker.stride ({cfg.tracker.stride})"
            )
        self.cfg = cfg
        self.feature_extractor = DPTHead(fe_cfg)
        self.tracker = Tracker(cfg.tracker)

    def forward(
        self,
        aggregated_tokens_list: Sequence[Tensor | None],
        images: Tensor,
        patch_start_idx: int,
        query_points: Tensor,
        iters: int | None = None,
    ) -> tuple[list[Tensor], Tensor, Tensor | None]:
        """Track ``query_points`` (``(B, N, 2)``, or ``(N, 2)`` / ``(1, N, 2)`` shared by the batch).

        Query points are pixel ``(x, y)`` positions in frame 0.

        ``aggregated_tokens_list`` holds the aggregator outputs ``(B, S, P, dim_in)``, ``images`` is
        ``(B, S, 3, H, W)``. Returns ``(track_list, vis, conf)``: one ``(B, S, N, 2)`` tensor per
        iteration in input pixels (the last is the answer), visibility ``(B, S, N)`` and confidence
        ``(B, S, N)`` in ``(0, 1)`` (``None`` when the tracker predicts no confidence).
        """
        if images.ndim != 5:
            raise DataError(f"track head images must be (B, S, 3, H, W), got shape {tuple(images.shape)}")
        batch = images.shape[0]
        if query_points.ndim == 2:
            query_points = query_points[None]
        if query_points.ndim != 3 or query_points.shape[-1] != 2 or query_points.shape[0] not in (1, batch):
            raise DataError(
                f"query_points must be (B, N, 2), (1, N, 2) or (N, 2) with B = {batch}, "
                f"got shape {tuple(query_points.shape)}"
            )
        query_points = query_points.expand(batch, -1, -1)
        iters = self.cfg.iters if iters is None else iters
        if iters < 1:
            raise ConfigError(f"track head iters must be >= 1, got {iters}")
        fmaps = self.feature_extractor(aggregated_tokens_list, images, patch_start_idx)
        return self.tracker(query_points, fmaps, iters)
