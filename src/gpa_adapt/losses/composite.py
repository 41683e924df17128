"""``GPALoss``: the paper's objective assembled from registered terms.

For every sampled pair (t, s) and pixel p the per-source cost is

    C_s(p) = w_{t,s} · Σ_k λ_k · map_k(p)            (pixel terms, e.g. photo·(1-geo) and geo)

with ``w_{t,s}`` the product of the weight terms (decay). The per-target cost is the aggregation
over the valid sources (min), the valid set V is "some source valid" AND every mask term
(auto-mask), the reconstruction is

    L_recon = (1/|V|) Σ_{p∈V} ρ_t · C_t(p) · agg_s C_s(p)

(``C_t`` confidence when present, ``ρ_t`` the direction weight: 1 for forward targets,
``lambda_rev`` for reverse targets), and the total adds ``λ_c · mean_V(-log C_t)`` and every scalar
term ``λ_k · value_k`` (smoothness, pose auxiliaries, custom terms).

The config forms (defaults, the list and mapping forms of ``terms``, merging over the defaults) live
in :mod:`gpa_adapt.losses.loss_config`; this module is the pipeline (the chunked per-pair stage, the
reconstruction with decay, selection, masks and confidence, the scalar terms, the blurred levels).

Why this module is long: those stages are one forward over the loss's own state (its terms, pair
cache and chunking); split into modules, each would reach into the others' private methods.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from gpa_adapt.errors import ConfigError
from gpa_adapt.geometry.se3 import relative_pose
from gpa_adapt.geometry.warp import ConcatenatedWarp, WarpResult, inverse_warp_pairs
from gpa_adapt.losses.blur import blur_levels, gaussian_blur
from gpa_adapt.losses.context import LossBatch, LossContext, as_loss_batch
from gpa_adapt.losses.loss_config import (
    context_settings,
    default_loss_config,
    loss_arguments,
    plain_config,
    term_specs,
    validate_sampling,
)
from gpa_adapt.losses.photometric import FrameStats
from gpa_adapt.losses.registry import build_loss_term, get_loss_term
from gpa_adapt.losses.sampling import PairSet, sample_pairs

__all__ = ["GPALoss", "LossOutput"]


@dataclass
class LossOutput:
    """Result of :class:`GPALoss`.

    Attributes:
        total: scalar loss to back-propagate.
        parts: detached scalar tensors for logging: every term's (unweighted) value, ``recon``,
            ``valid_fraction`` (|V| over all target pixels), ``warp_valid_fraction``,
            ``automask_fraction`` (share of warpable pixels removed by masks), ``winner_gap_mean``
            (mean ``|t - s|`` of the winning source over V) and ``winner_gap/<g>`` (share of V won
            by sources ``g`` frames away), ``<term>_active`` (0 where an optional input is absent).
        maps: detached per-target maps ``loss`` (final cost, 0 outside V) and ``valid`` (V), both
            ``(B, T, H, W)``, plus ``targets`` ``(T,)`` for visualisation.
    """

    total: Tensor
    parts: dict[str, Tensor] = field(default_factory=dict)
    maps: dict[str, Tensor] = field(default_factory=dict)


class GPALoss(nn.Module):
    """The GPA-VGGT training objective (see the module docstring for the equations).

    Args:
        terms: term specs, list form ``[{name, weight, enabled, **options}]`` or mapping form
            ``{name: {weight, enabled, **options}}``; used exactly as given (None: the paper's
            terms). A term with ``weight: 0`` or ``enabled: false`` is off.
        sampling: keyword arguments of :func:`gpa_adapt.losses.sampling.sample_pairs` (``mode``,
            ``num_anchors``, ``lambda_rev``, ``max_sources``, ``anchors``).
        aggregation: ``{name: min_select, mode: min|mean|softmin, tau}``.
        min_depth: depths at or below it are invalid in the warps.
        pair_chunk: pairs per batched chunk of the photometric errors (None: sized to the CPU
            cache, one chunk on accelerators; 0: always one chunk). A speed / memory knob only:
            the result does not depend on it.
        blur_sigmas: Gaussian blurs (pixels) at which the reconstruction is also computed, the
            reconstruction part being the mean over the sharp and blurred levels (``[]``: the paper's
            loss); see :mod:`gpa_adapt.losses.blur`. Logged per level as ``recon_blur<sigma>``.

    Example:
        >>> loss = GPALoss.from_config({"aggregation": {"mode": "mean"}})  # doctest: +SKIP
        >>> out = loss({"images": x, "depth": d, "poses": P, "intrinsics": K})  # doctest: +SKIP
        >>> out.total.backward()  # doctest: +SKIP
    """

    def __init__(
        self,
        terms: Sequence[Mapping[str, Any]] | Mapping[str, Any] | None = None,
        *,
        sampling: Mapping[str, Any] | None = None,
        aggregation: Mapping[str, Any] | None = None,
        min_depth: float = 1e-3,
        pair_chunk: int | None = None,
        blur_sigmas: Sequence[float] = (),
    ) -> None:
        super().__init__()
        defaults = default_loss_config()
        specs = term_specs(defaults["terms"] if terms is None else terms)
        sampling = dict(defaults["sampling"] if sampling is None else plain_config(sampling))
        aggregation = dict(defaults["aggregation"] if aggregation is None else plain_config(aggregation))
        validate_sampling(sampling)
        self.sampling = sampling
        self.min_depth = float(min_depth)
        if pair_chunk is not None and (
            isinstance(pair_chunk, bool) or not isinstance(pair_chunk, int) or pair_chunk < 0
        ):
            raise ConfigError(f"loss.pair_chunk must be a non-negative integer or null, got {pair_chunk!r}")
        self.pair_chunk = pair_chunk
        self.blur_sigmas = blur_levels(blur_sigmas)

        aggregation_name = aggregation.pop("name", "min_select")
        if get_loss_term(aggregation_name).kind != "aggregation":
            raise ConfigError(f"loss.aggregation.name {aggregation_name!r} is not an aggregation term")
        self.aggregator = build_loss_term(aggregation_name, aggregation)

        self.terms = nn.ModuleDict()
        self.weights: dict[str, float] = {}
        self.kinds: dict[str, str] = {}
        seen: set[str] = set()
        for spec in specs:
            spec = dict(spec)
            name = str(spec.pop("name"))
            if name in seen:
                raise ConfigError(f"loss.terms: term {name!r} is listed twice")
            seen.add(name)
            weight = spec.pop("weight", 1.0)
            enabled = spec.pop("enabled", True)
            try:
                weight = float(weight)
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"loss.terms.{name}.weight must be a number, got {weight!r}") from exc
            if not isinstance(enabled, bool):
                raise ConfigError(f"loss.terms.{name}.enabled must be true or false, got {enabled!r}")
            if not (math.isfinite(weight) and weight >= 0.0):
                raise ConfigError(
                    f"loss.terms.{name}.weight={weight!r}: expected a finite number >= 0 (0 switches the"
                    " term off); a negative weight would reward the error it measures"
                )
            if not enabled or weight == 0.0:
                continue
            try:
                term = build_loss_term(name, spec)
            except ConfigError as err:
                if f"loss.terms.{name}" in str(err):
                    raise
                raise ConfigError(f"loss.terms.{name}: {err}") from None
            if term.kind == "aggregation":
                raise ConfigError(f"loss.terms.{name} is an aggregation; set it under loss.aggregation.name")
            self.terms[name] = term
            self.weights[name] = weight
            self.kinds[name] = term.kind
        self.context_settings = context_settings(self.terms)
        self.ssim_weight = float(self.context_settings.get("ssim_weight", 0.85))
        self._pair_cache: dict[tuple[int, str], PairSet] = {}

    @property
    def requires(self) -> tuple[str, ...]:
        """Optional batch inputs some active term needs (e.g. ``poses_reverse`` for ``cycle``).

        The trainer computes them only when asked: the time-reversed pass costs a second forward.
        """
        needed = {key for term in self.terms.values() for key in getattr(term, "requires", ())}
        return tuple(sorted(needed))

    @classmethod
    def from_config(cls, cfg: Any = None) -> GPALoss:
        """Build from a recipe's ``loss`` section.

        ``cfg`` may be None (the paper's objective), a list of ``{name, weight, **options}`` (exactly
        these terms, default sampling and aggregation) or a mapping ``{terms, sampling,
        aggregation, min_depth, pair_chunk}``. The mapping form is merged over :func:`default_loss_config` (so
        ``{"aggregation": {"mode": "mean"}}`` is the full objective with mean aggregation), except
        that a ``terms`` *list* inside it replaces the default terms. omegaconf containers work.
        """
        return cls(**loss_arguments(cfg))

    def pairs(self, num_frames: int, device: torch.device | str = "cpu") -> PairSet:
        """The (cached) :class:`~gpa_adapt.losses.sampling.PairSet` for windows of ``num_frames``."""
        key = (num_frames, str(device))
        if key not in self._pair_cache:
            self._pair_cache[key] = sample_pairs(num_frames, **self.sampling, device=device)
        return self._pair_cache[key]

    def _of_kind(self, kind: str) -> list[tuple[str, nn.Module, float]]:
        return [
            (name, term, self.weights[name]) for name, term in self.terms.items() if self.kinds[name] == kind
        ]

    def forward(self, batch: Any) -> LossOutput:
        """Compute the loss of a batch (mapping, dataclass or object with the documented fields).

        Args:
            batch: ``images`` (B, S, 3, H, W) in [0, 1], ``depth`` (B, S, H, W) metric, ``poses``
                (B, S, 4, 4) camera-to-world relative to frame 0, ``intrinsics`` (B, 3, 3) or
                (B, S, 3, 3) (used for the warps); optional ``conf`` (B, S, H, W),
                ``pred_intrinsics`` (B, 3, 3) / (B, S, 3, 3), ``poses_reverse`` (B, S, 4, 4).

        Returns:
            :class:`LossOutput`.
        """
        data = as_loss_batch(batch)
        b, s, h, w = data.shape
        pairs = self.pairs(s, data.images.device)
        parts: dict[str, Tensor] = {}
        ctx, cost = self._per_pair_stage(data, pairs, parts)
        warp = ctx.warp
        zero = data.images.new_zeros(())
        total = zero
        parts["warp_valid_fraction"] = warp.valid.float().mean()
        parts["num_pairs"] = zero + pairs.num_pairs

        if cost is not None:
            recon_total, maps = self._reconstruction(ctx, cost, parts)
            total = total + (recon_total + self._blurred_reconstruction(data, pairs, parts)) / (
                1 + len(self.blur_sigmas)
            )
        else:
            ctx.target_valid = torch.zeros(
                b, pairs.targets.numel(), h, w, dtype=torch.bool, device=zero.device
            )
            maps = {}

        for name, term, weight in self._of_kind("scalar"):
            value = term(ctx)
            if value is None:
                parts[name] = zero
                parts[f"{name}_active"] = zero
                continue
            if not isinstance(value, Tensor) or value.dim() != 0:
                raise ConfigError(
                    f"loss term {name!r} (kind 'scalar') must return a 0-dim tensor or None, "
                    f"got {getattr(value, 'shape', type(value).__name__)}"
                )
            parts[name] = value
            parts[f"{name}_active"] = zero + 1
            total = total + weight * value
        parts["total"] = total
        return LossOutput(total=total, parts={k: v.detach() for k, v in parts.items()}, maps=maps)

    def _blurred_reconstruction(self, data: LossBatch, pairs: PairSet, parts: dict[str, Tensor]) -> Tensor:
        """Sum of the reconstruction part over the blurred copies of the images (0 without any)."""
        total = data.images.new_zeros(())
        flat = data.images.flatten(0, 1)
        for sigma in self.blur_sigmas:
            blurred = dataclasses.replace(data, images=gaussian_blur(flat, sigma).view_as(data.images))
            level_parts: dict[str, Tensor] = {}
            ctx, cost = self._per_pair_stage(blurred, pairs, level_parts)
            assert cost is not None  # the same pixel terms gave the sharp level a cost
            recon, _ = self._reconstruction(ctx, cost, level_parts)
            parts[f"recon_blur{sigma:g}"] = level_parts["recon"]
            total = total + recon
        return total

    def _pair_step(self, data: LossBatch, num_pairs: int) -> int:
        """Pairs per chunk of the per-pair stage: ``pair_chunk``, or on CPU about 8 MiB of warped
        image per chunk (measured best at 154x518; one chunk on accelerators or with
        ``pair_chunk=0``)."""
        if self.pair_chunk is not None:
            return self.pair_chunk or num_pairs
        if data.images.device.type != "cpu":
            return num_pairs
        per_pair = data.images[:, 0].numel() * data.images.element_size()
        return max(1, (8 << 20) // max(per_pair, 1))

    def _context(
        self, data: LossBatch, pairs: PairSet, warp: WarpResult, frame_stats: FrameStats | None = None
    ) -> LossContext:
        return LossContext(
            data,
            pairs,
            warp,
            ssim_weight=self.ssim_weight,
            aggregate_fn=self.aggregator,
            pair_chunk=0 if self.pair_chunk == 0 else None,
            frame_stats=frame_stats,
        )

    def _per_pair_stage(
        self, data: LossBatch, pairs: PairSet, parts: dict[str, Tensor]
    ) -> tuple[LossContext, Tensor | None]:
        """Warps and pixel terms of all pairs, in chunks of pairs, and the full context.

        Every op is batched over the pairs of a chunk; on CPU the chunks are sized so that a chunk's
        intermediates (and their backward) stay in cache, which is much faster than streaming
        ``(B, P, 3, H, W)`` tensors through memory. Pixel terms map each pair on its own, so the
        per-pair values, hence every result, do not depend on the chunking.
        """
        poses_rel = relative_pose(data.poses, pairs.target_idx, pairs.source_idx)
        step = self._pair_step(data, pairs.num_pairs)
        stats = FrameStats(data.images.reshape(-1, *data.images.shape[2:])) if self.ssim_weight else None
        chunks = []
        for start in range(0, pairs.num_pairs, step):
            sub = slice(start, min(start + step, pairs.num_pairs))
            subset = dataclasses.replace(
                pairs,
                target_idx=pairs.target_idx[sub],
                source_idx=pairs.source_idx[sub],
                reverse=pairs.reverse[sub],
            )
            warp = inverse_warp_pairs(
                data.images, data.depth, poses_rel[:, sub], data.intrinsics, subset.target_idx,
                subset.source_idx, min_depth=self.min_depth,
            )  # fmt: skip
            chunk_ctx = self._context(data, subset, warp, stats)
            chunks.append((chunk_ctx, self._pixel_maps(chunk_ctx)))
        if len(chunks) == 1:
            ctx, maps = chunks[0]
            ctx.pairs = pairs
        else:
            ctx = self._context(data, pairs, ConcatenatedWarp([c.warp for c, _ in chunks]), stats)
            ctx.adopt_pair_maps([c for c, _ in chunks])
            maps = [
                (name, weight, torch.cat([m[i][2] for _, m in chunks], dim=1))
                for i, (name, weight, _) in enumerate(chunks[0][1])
            ]
        return ctx, self._pixel_cost(ctx, maps, parts)

    def _pixel_maps(self, ctx: LossContext) -> list[tuple[str, float, Tensor]]:
        """``(name, weight, map)`` of every pixel term, maps ``(B, P, H, W)``."""
        valid_pairs = ctx.valid
        maps = []
        for name, term, weight in self._of_kind("pixel"):
            value = term(ctx)
            if not isinstance(value, Tensor) or value.shape != valid_pairs.shape:
                raise ConfigError(
                    f"loss term {name!r} (kind 'pixel') must return a (B, P, H, W) = "
                    f"{tuple(valid_pairs.shape)} tensor, got {getattr(value, 'shape', type(value).__name__)}"
                )
            maps.append((name, weight, value))
        return maps

    @staticmethod
    def _pixel_cost(
        ctx: LossContext, maps: list[tuple[str, float, Tensor]], parts: dict[str, Tensor]
    ) -> Tensor | None:
        """``Σ_k λ_k map_k`` over the pixel terms, ``(B, P, H, W)`` (None without pixel terms)."""
        valid_pairs = ctx.valid
        pair_count = valid_pairs.sum().clamp(min=1)
        cost = None
        for name, weight, value in maps:
            parts[name] = value.detach().masked_fill(~valid_pairs, 0.0).sum() / pair_count
            weighted = value if weight == 1.0 else weight * value  # 1 · x is x: skip a full-size op
            cost = weighted if cost is None else cost + weighted
        return cost

    def _reconstruction(
        self, ctx: LossContext, cost: Tensor, parts: dict[str, Tensor]
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Decay, source selection, masks and confidence: ``L_recon + λ_c · E_V[-log C]`` and maps."""
        pairs = ctx.pairs
        zero = cost.new_zeros(())
        total = zero
        for name, term, _ in self._of_kind("weight"):
            factor = term(ctx)
            if factor.dim() == 1:
                factor = factor[None, :, None, None]
            parts[f"{name}_mean"] = factor.mean()
            cost = cost * factor
        selected = ctx.aggregate(cost, ctx.valid)
        valid = selected.valid
        for name, term, _ in self._of_kind("mask"):
            keep = term(ctx)
            parts[f"{name}_fraction"] = (valid & ~keep).sum() / valid.sum().clamp(min=1)
            valid = valid & keep
        ctx.target_valid = valid
        final = selected.value
        for name, term, weight in self._of_kind("confidence"):
            conf = term(ctx)
            if conf is None:
                parts[name] = zero
                parts[f"{name}_active"] = zero
                continue
            ctx.confidence = conf if ctx.confidence is None else ctx.confidence * conf
            final = final * conf
            regulariser = getattr(term, "regulariser", None)
            reg = regulariser(conf, valid) if regulariser is not None else zero
            parts[name] = reg
            parts[f"{name}_mean"] = torch.where(valid, conf, zero).sum() / valid.sum().clamp(min=1)
            parts[f"{name}_active"] = zero + 1
            total = total + weight * reg
        direction = pairs.target_weight.to(final.dtype)[None, :, None, None]
        final_map = (direction * final).masked_fill(~valid, 0.0)
        recon = final_map.sum() / valid.sum().clamp(min=1)
        parts["recon"] = recon
        parts["valid_fraction"] = valid.float().mean()
        self._winner_stats(parts, pairs, selected.winner, valid)
        return total + recon, {"loss": final_map.detach(), "valid": valid, "targets": pairs.targets}

    @staticmethod
    def _winner_stats(parts: dict[str, Tensor], pairs: PairSet, winner: Tensor, valid: Tensor) -> None:
        gap = pairs.time_gap.to(winner.device)[winner].flatten()
        weight = valid.flatten().float()
        count = weight.sum().clamp(min=1)
        parts["winner_gap_mean"] = (gap.float() * weight).sum() / count
        histogram = weight.new_zeros(pairs.num_frames).scatter_add_(0, gap, weight) / count
        for g in range(1, pairs.num_frames):
            parts[f"winner_gap/{g}"] = histogram[g]

    def extra_repr(self) -> str:
        weights = ", ".join(f"{name}={weight:g}" for name, weight in self.weights.items())
        blur = f", blur_sigmas={list(self.blur_sigmas)}" if self.blur_sigmas else ""
        return f"weights({weights}), sampling={self.sampling}{blur}"
