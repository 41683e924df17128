"""Infer a :class:`VGGTConfig` from the tensor shapes of a VGGT state dict.

Most sizes are visible in the shapes; the rest (head counts of layers without QK-norm, DPT taps,
activations, iteration counts...) follow documented conventions taken from VGGT-1B, reported as
"assumed" so that callers can see, and override, what was not read from the file.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

from gpa_adapt.backbone.config import (
    AggregatorConfig,
    CameraHeadConfig,
    DinoConfig,
    DPTHeadConfig,
    TrackHeadConfig,
    VGGTConfig,
)
from gpa_adapt.errors import CheckpointError, ConfigError

__all__ = ["apply_overrides", "infer_config", "infer_config_with_assumptions"]


class _Shapes:
    """Shape look-ups with errors that name the checkpoint and the key."""

    def __init__(self, shapes: Mapping[str, Sequence[int]], where: str) -> None:
        self.shapes = {k: tuple(int(n) for n in v) for k, v in shapes.items()}
        self.where = where

    def __contains__(self, key: str) -> bool:
        return key in self.shapes

    def __getitem__(self, key: str) -> tuple[int, ...]:
        if key not in self.shapes:
            raise CheckpointError(f"{self.where} lacks tensor {key!r}, needed to infer the network size")
        return self.shapes[key]

    def dim(self, key: str, axis: int, ndim: int | None = None) -> int:
        shape = self[key]
        if ndim is not None and len(shape) != ndim:
            raise CheckpointError(
                f"{self.where}: tensor {key!r} has shape {shape}, expected {ndim} dimensions"
            )
        return shape[axis]

    def count(self, prefix: str) -> int:
        """Number of numbered children ``prefix0.``, ``prefix1.``, ... (must be contiguous)."""
        indices = set()
        for key in self.shapes:
            if key.startswith(prefix):
                index = key[len(prefix) :].split(".", 1)[0]
                if index.isdigit():
                    indices.add(int(index))
        if indices and indices != set(range(len(indices))):
            raise CheckpointError(
                f"{self.where}: blocks {prefix}* are not numbered 0..n-1 (found {sorted(indices)})"
            )
        return len(indices)

    def has_prefix(self, prefix: str) -> bool:
        return any(key.startswith(prefix) for key in self.shapes)


_REFERENCE = VGGTConfig.preset("vggt-1b")
_REFERENCE_TAPS_DEPTH = _REFERENCE.aggregator.depth


def _scaled_taps(depth: int, n_taps: int) -> tuple[int, ...]:
    """DPT tap layers: VGGT-1B's ``(4, 11, 17, 23)`` at depth 24, scaled to ``depth`` and rounded down."""
    taps = _REFERENCE.depth_head.intermediate_layer_idx
    if n_taps != len(taps):
        raise CheckpointError(f"DPT heads with {n_taps} taps are not supported (VGGT uses {len(taps)})")
    return tuple(i * depth // _REFERENCE_TAPS_DEPTH for i in taps)


def _num_heads(width: int, head_dim: int) -> int:
    return width // head_dim if head_dim > 0 and width % head_dim == 0 and width >= head_dim else 1


def _assumed_fields(config: Any, visible: set[str], path: str, out: dict[str, Any]) -> None:
    """Record into ``out`` every field of ``config`` not in ``visible`` (value from convention)."""
    for f in dataclasses.fields(config):
        if f.name in visible or f.name in _NO_EFFECT_FIELDS:
            continue
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            continue
        out[f"{path}.{f.name}"] = value


_NO_EFFECT_FIELDS = {"init_values", "frames_chunk_size"}
"""Fields that change initialisation or chunking only, never the loaded network's outputs."""


def _infer_dino(s: _Shapes, patch: int, head_dim: int, assumed: dict[str, Any]) -> DinoConfig:
    p = "aggregator.patch_embed."
    embed, in_chans, patch_h, patch_w = s[p + "patch_embed.proj.weight"]
    if patch_h != patch_w:
        raise CheckpointError(f"{s.where}: non-square patch kernel {patch_h}x{patch_w} is not supported")
    tokens = s.dim(p + "pos_embed", 1, 3) - 1
    grid = math.isqrt(tokens)
    if grid * grid != tokens:
        raise CheckpointError(f"{s.where}: {p}pos_embed has {tokens + 1} entries, not 1 + a square grid")
    block = p + "blocks.0."
    visible = dict(
        img_size=grid * patch,
        patch_size=patch,
        in_chans=in_chans,
        embed_dim=embed,
        depth=s.count(p + "blocks."),
        mlp_ratio=s.dim(block + "mlp.fc1.weight", 0) / embed,
        qkv_bias=block + "attn.qkv.bias" in s,
        proj_bias=block + "attn.proj.bias" in s,
        ffn_bias=block + "mlp.fc1.bias" in s,
        num_register_tokens=s.dim(p + "register_tokens", 1) if p + "register_tokens" in s else 0,
        qk_norm=block + "attn.q_norm.weight" in s,
    )
    if block + "ls1.gamma" not in s:
        visible["init_values"] = None
    if visible["qk_norm"]:
        visible["num_heads"] = _num_heads(embed, s.dim(block + "attn.q_norm.weight", 0))
    config = dataclasses.replace(_REFERENCE.aggregator.patch_embed, **visible)
    if not visible["qk_norm"]:
        config.num_heads = _num_heads(embed, head_dim)
    _assumed_fields(config, set(visible), "aggregator.patch_embed", assumed)
    return config


def _infer_aggregator(s: _Shapes, assumed: dict[str, Any]) -> AggregatorConfig:
    p = "aggregator."
    embed = s.dim(p + "camera_token", -1, 4)
    patch = s.dim(p + "patch_embed.patch_embed.proj.weight", 2, 4)
    block = p + "frame_blocks.0."
    depth = s.count(p + "frame_blocks.")
    if depth == 0 or s.count(p + "global_blocks.") != depth:
        raise CheckpointError(
            f"{s.where}: {depth} frame blocks but {s.count(p + 'global_blocks.')} global blocks "
            "(need the same number, at least one)"
        )
    qk_norm = block + "attn.q_norm.weight" in s
    head_dim = s.dim(block + "attn.q_norm.weight", 0) if qk_norm else 64
    visible = dict(
        patch_size=patch,
        embed_dim=embed,
        depth=depth,
        mlp_ratio=s.dim(block + "mlp.fc1.weight", 0) / embed,
        num_register_tokens=s.dim(p + "register_token", 2, 4),
        qkv_bias=block + "attn.qkv.bias" in s,
        proj_bias=block + "attn.proj.bias" in s,
        ffn_bias=block + "mlp.fc1.bias" in s,
        qk_norm=qk_norm,
    )
    if block + "ls1.gamma" not in s:
        visible["init_values"] = None
    if qk_norm:
        visible["num_heads"] = _num_heads(embed, head_dim)
    dino = _infer_dino(s, patch, head_dim, assumed)
    config = dataclasses.replace(_REFERENCE.aggregator, img_size=dino.img_size, patch_embed=dino, **visible)
    if not qk_norm:
        config.num_heads = _num_heads(embed, head_dim)
    _assumed_fields(config, {*visible, "img_size"}, "aggregator", assumed)
    return config


def _infer_camera(s: _Shapes, aggregator_heads: int, assumed: dict[str, Any]) -> CameraHeadConfig:
    p = "camera_head."
    dim_in = s.dim(p + "token_norm.weight", 0)
    encoding = s.dim(p + "empty_pose_tokens", -1)
    if encoding != 9:
        raise CheckpointError(
            f"{s.where}: camera head predicts {encoding} numbers per frame; "
            "only 9 (absT_quaR_FoV) is supported"
        )
    visible: dict[str, Any] = dict(
        dim_in=dim_in,
        trunk_depth=s.count(p + "trunk."),
        mlp_ratio=s.dim(p + "trunk.0.mlp.fc1.weight", 0) / dim_in,
        pose_encoding_type="absT_quaR_FoV",
    )
    if p + "trunk.0.ls1.gamma" not in s:
        visible["init_values"] = None
    config = dataclasses.replace(_REFERENCE.camera_head, **visible)
    config.num_heads = aggregator_heads if dim_in % aggregator_heads == 0 else 1
    _assumed_fields(config, set(visible), "camera_head", assumed)
    return config


def _infer_dpt(
    s: _Shapes, p: str, template: DPTHeadConfig, depth: int, patch: int, assumed: dict[str, Any]
) -> DPTHeadConfig:
    n_taps = s.count(p + "projects.")
    feature_only = p + "scratch.output_conv2.0.weight" not in s
    features = s.dim(p + "scratch.layer1_rn.weight", 0, 4)
    visible: dict[str, Any] = dict(
        dim_in=s.dim(p + "norm.weight", 0),
        patch_size=patch,
        features=features,
        out_channels=tuple(s.dim(f"{p}projects.{k}.weight", 0) for k in range(n_taps)),
        feature_only=feature_only,
        output_dim=s.dim(p + "scratch.output_conv1.weight", 0)
        if feature_only
        else s.dim(p + "scratch.output_conv2.2.weight", 0),
    )
    config = dataclasses.replace(template, intermediate_layer_idx=_scaled_taps(depth, n_taps), **visible)
    _assumed_fields(config, set(visible), p.rstrip("."), assumed)
    return config


def _split_correlation(width: int, default_radius: int) -> tuple[int, int]:
    """``(levels, radius)`` with ``levels * (2r+1)^2 == width``: the largest ``r <= default_radius``."""
    for radius in range(default_radius, -1, -1):
        window = (2 * radius + 1) ** 2
        if width % window == 0:
            return width // window, radius
    return width, 0


def _infer_track(s: _Shapes, depth: int, patch: int, assumed: dict[str, Any]) -> TrackHeadConfig:
    reference = _REFERENCE.track_head
    feature_extractor = _infer_dpt(
        s, "track_head.feature_extractor.", reference.feature_extractor, depth, patch, assumed
    )
    p = "track_head.tracker."
    hidden = s.dim(p + "updateformer.input_transform.weight", 0)
    levels, radius = _split_correlation(s.dim(p + "corr_mlp.fc1.weight", 1, 2), reference.tracker.corr_radius)
    visible: dict[str, Any] = dict(
        latent_dim=s.dim(p + "fmap_norm.weight", 0),
        hidden_size=hidden,
        corr_levels=levels,
        use_spaceatt=s.has_prefix(p + "updateformer.space_virtual_blocks."),
        depth=s.count(p + "updateformer.time_blocks."),
        predict_conf=s.has_prefix(p + "conf_predictor."),
        mlp_ratio=s.dim(p + "updateformer.time_blocks.0.mlp.fc1.weight", 0) / hidden,
        num_virtual_tracks=s.dim(p + "updateformer.virual_tracks", 1, 4),
    )
    tracker = dataclasses.replace(reference.tracker, corr_radius=radius, **visible)
    _assumed_fields(tracker, set(visible), "track_head.tracker", assumed)
    config = dataclasses.replace(reference, feature_extractor=feature_extractor, tracker=tracker)
    assumed["track_head.iters"] = config.iters
    return config


def infer_config_with_assumptions(
    shapes: Mapping[str, Sequence[int]],
    overrides: Mapping[str, Any] | None = None,
    *,
    where: str = "checkpoint",
) -> tuple[VGGTConfig, dict[str, Any]]:
    """:func:`infer_config` plus the fields it could not see, as ``{dotted.path: value used}``.

    Overridden fields are removed from the assumptions.
    """
    s = _Shapes(shapes, where)
    assumed: dict[str, Any] = {}
    aggregator = _infer_aggregator(s, assumed)
    depth, patch = aggregator.depth, aggregator.patch_size
    reference = _REFERENCE
    config = VGGTConfig(
        img_size=aggregator.img_size,
        patch_size=patch,
        embed_dim=aggregator.embed_dim,
        aggregator=aggregator,
        camera_head=_infer_camera(s, aggregator.num_heads, assumed) if s.has_prefix("camera_head.") else None,
        depth_head=_infer_dpt(s, "depth_head.", reference.depth_head, depth, patch, assumed)
        if s.has_prefix("depth_head.")
        else None,
        point_head=_infer_dpt(s, "point_head.", reference.point_head, depth, patch, assumed)
        if s.has_prefix("point_head.")
        else None,
        track_head=_infer_track(s, depth, patch, assumed) if s.has_prefix("track_head.") else None,
    )
    if overrides:
        config = apply_overrides(config, overrides)
        for key in overrides:
            assumed.pop(key, None)
    return config, assumed


def infer_config(
    shapes: Mapping[str, Sequence[int]], overrides: Mapping[str, Any] | None = None
) -> VGGTConfig:
    """The :class:`VGGTConfig` whose state dict has these tensor shapes (keys without prefix).

    Read from shapes: image and patch size, embed dims, depths, MLP ratios, biases, register
    tokens, QK-norm, which heads exist, DPT channels/features/outputs, camera trunk depth, tracker
    latent/hidden sizes, depth, virtual tracks, confidence output.

    Not visible in shapes, taken by convention (override with ``overrides={"a.b": value}``):

    * head counts of layers without QK-norm: the DINO embedder uses the aggregator's head dim (seen
      in ``q_norm``; 64 in VGGT-1B, the 64 convention applies when there is no QK-norm anywhere),
      the camera trunk as many heads as the aggregator (16 on 2048 channels in VGGT-1B), the tracker
      VGGT-1B's 8 (``nn.MultiheadAttention`` packs heads invisibly);
    * DPT taps: VGGT-1B's ``(4, 11, 17, 23)`` scaled to the aggregator depth and rounded down;
    * the split of the tracker's correlation width into ``levels * (2r+1)^2``: the largest radius up
      to VGGT-1B's 4 that divides it;
    * activations, RoPE frequency, alternation order, iteration counts, strides, DPT positional
      embedding and down ratio per head role: VGGT-1B's values.
    """
    return infer_config_with_assumptions(shapes, overrides)[0]


def apply_overrides(config: VGGTConfig, overrides: Mapping[str, Any]) -> VGGTConfig:
    """A copy of ``config`` with dotted-path fields replaced, e.g. ``{"camera_head.num_heads": 4}``."""
    data = config.to_dict()
    for path, value in overrides.items():
        node = data
        parts = path.split(".")
        for depth, part in enumerate(parts):
            if not isinstance(node, dict) or part not in node:
                valid = sorted(node) if isinstance(node, dict) else []
                raise ConfigError(
                    f"override {path!r}: no field {'.'.join(parts[: depth + 1])!r} (valid: {valid})"
                )
            if depth == len(parts) - 1:
                node[part] = list(value) if isinstance(value, tuple) else value
            else:
                node = node[part]
    return VGGTConfig.from_dict(data)
