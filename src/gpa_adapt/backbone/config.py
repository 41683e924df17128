"""Typed, nested configuration of a VGGT-compatible network.

``VGGTConfig.preset("vggt-1b")`` is the official model; ``VGGTConfig.from_reference(cfg)`` takes the
``config`` block of a reference-vector JSON (``tests/data/tiny-reference.json``); ``to_dict`` /
``from_dict`` round-trip through plain containers (stored in checkpoint metadata).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from gpa_adapt.errors import ConfigError

__all__ = [
    "AggregatorConfig",
    "CameraHeadConfig",
    "DPTHeadConfig",
    "DinoConfig",
    "TrackHeadConfig",
    "TrackerConfig",
    "VGGTConfig",
]


@dataclass
class DinoConfig:
    """DINOv2-style ViT patch embedder (ViT-L/14 with 4 registers for VGGT-1B)."""

    img_size: int = 518
    patch_size: int = 14
    in_chans: int = 3
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    proj_bias: bool = True
    ffn_bias: bool = True
    init_values: float = 1.0
    num_register_tokens: int = 4
    interpolate_antialias: bool = True
    interpolate_offset: float = 0.0
    qk_norm: bool = False


@dataclass
class AggregatorConfig:
    """Alternating frame/global attention backbone."""

    img_size: int = 518
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    qkv_bias: bool = True
    proj_bias: bool = True
    ffn_bias: bool = True
    aa_order: tuple[str, ...] = ("frame", "global")
    aa_block_size: int = 1
    qk_norm: bool = True
    rope_freq: float = 100.0
    init_values: float = 0.01
    patch_embed: DinoConfig = field(default_factory=DinoConfig)


@dataclass
class CameraHeadConfig:
    """Iterative camera regressor (pose encoding ``absT_quaR_FoV``)."""

    dim_in: int = 2048
    trunk_depth: int = 4
    num_heads: int = 16
    mlp_ratio: float = 4.0
    init_values: float = 0.01
    pose_encoding_type: str = "absT_quaR_FoV"
    trans_act: str = "linear"
    quat_act: str = "linear"
    fl_act: str = "relu"
    num_iterations: int = 4


@dataclass
class DPTHeadConfig:
    """DPT dense head (depth, points, or track features when ``feature_only``)."""

    dim_in: int = 2048
    patch_size: int = 14
    output_dim: int = 2
    activation: str = "exp"
    conf_activation: str = "expp1"
    features: int = 256
    out_channels: tuple[int, ...] = (256, 512, 1024, 1024)
    intermediate_layer_idx: tuple[int, ...] = (4, 11, 17, 23)
    pos_embed: bool = True
    feature_only: bool = False
    down_ratio: int = 1
    frames_chunk_size: int = 8


@dataclass
class TrackerConfig:
    """Iterative point tracker of the track head."""

    stride: int = 2
    corr_levels: int = 7
    corr_radius: int = 4
    latent_dim: int = 128
    hidden_size: int = 384
    use_spaceatt: bool = True
    depth: int = 6
    max_scale: int = 518
    predict_conf: bool = True
    num_heads: int = 8
    mlp_ratio: float = 4.0
    num_virtual_tracks: int = 64


@dataclass
class TrackHeadConfig:
    """DPT feature extractor plus tracker."""

    feature_extractor: DPTHeadConfig = field(
        default_factory=lambda: DPTHeadConfig(
            output_dim=128, features=128, pos_embed=False, feature_only=True, down_ratio=2
        )
    )
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    iters: int = 4


@dataclass
class VGGTConfig:
    """Every size of a VGGT-compatible network. A head set to ``None`` is absent."""

    img_size: int = 518
    patch_size: int = 14
    embed_dim: int = 1024
    aggregator: AggregatorConfig = field(default_factory=AggregatorConfig)
    camera_head: CameraHeadConfig | None = field(default_factory=CameraHeadConfig)
    depth_head: DPTHeadConfig | None = field(default_factory=DPTHeadConfig)
    point_head: DPTHeadConfig | None = field(
        default_factory=lambda: DPTHeadConfig(output_dim=4, activation="inv_log")
    )
    track_head: TrackHeadConfig | None = field(default_factory=TrackHeadConfig)

    HEADS = ("camera", "depth", "point", "track")

    @classmethod
    def preset(cls, name: str) -> VGGTConfig:
        """A named configuration: ``"vggt-1b"`` (the official model) or ``"tiny"`` (tests, demo)."""
        presets = {"vggt-1b": _vggt_1b, "tiny": _tiny}
        if name not in presets:
            raise ConfigError(f"unknown VGGT preset {name!r}; expected one of {sorted(presets)}")
        return presets[name]()

    @classmethod
    def from_reference(cls, cfg: dict[str, Any]) -> VGGTConfig:
        """Build from the ``config`` block of a reference-vector JSON file."""
        try:
            return _from_reference(cfg)
        except KeyError as err:
            raise ConfigError(f"reference config lacks key {err.args[0]!r}") from None

    def with_heads(self, heads: tuple[str, ...] | list[str]) -> VGGTConfig:
        """A copy with only the named heads kept (``camera``, ``depth``, ``point``, ``track``)."""
        unknown = set(heads) - set(self.HEADS)
        if unknown:
            raise ConfigError(f"unknown head(s) {sorted(unknown)}; expected a subset of {list(self.HEADS)}")
        updates = {f"{h}_head": None for h in self.HEADS if h not in heads}
        return dataclasses.replace(self, **updates)

    def head_layers(self) -> tuple[int, ...]:
        """Sorted aggregator layer numbers the configured heads read.

        The camera head reads the last layer; each DPT head (depth, point, the track head's feature
        extractor) its ``intermediate_layer_idx`` (negative indices count from the end). No heads: ``()``.
        """
        depth = self.aggregator.depth
        layers = {depth - 1} if self.camera_head is not None else set()
        dpts = [self.depth_head, self.point_head]
        if self.track_head is not None:
            dpts.append(self.track_head.feature_extractor)
        for head in dpts:
            if head is not None:
                layers.update(int(i) % depth for i in head.intermediate_layer_idx)
        return tuple(sorted(layers))

    @property
    def heads(self) -> tuple[str, ...]:
        """Names of the heads present."""
        return tuple(h for h in self.HEADS if getattr(self, f"{h}_head") is not None)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (JSON-serialisable)."""
        return _to_plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> VGGTConfig:
        """Inverse of :meth:`to_dict`; unknown keys are errors that name the key."""
        return _build(cls, data, "config")


def _to_plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _to_plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_to_plain(v) for v in value]
    return value


_NESTED: dict[tuple[type, str], type] = {
    (VGGTConfig, "aggregator"): AggregatorConfig,
    (VGGTConfig, "camera_head"): CameraHeadConfig,
    (VGGTConfig, "depth_head"): DPTHeadConfig,
    (VGGTConfig, "point_head"): DPTHeadConfig,
    (VGGTConfig, "track_head"): TrackHeadConfig,
    (AggregatorConfig, "patch_embed"): DinoConfig,
    (TrackHeadConfig, "feature_extractor"): DPTHeadConfig,
    (TrackHeadConfig, "tracker"): TrackerConfig,
}


def _build(kind: type, data: dict[str, Any] | None, where: str) -> Any:
    if data is None:
        return None
    names = {f.name: f for f in dataclasses.fields(kind)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in names:
            raise ConfigError(f"unknown key {where}.{key}; valid keys are {sorted(names)}")
        nested = _NESTED.get((kind, key))
        if nested is not None:
            value = _build(nested, value, f"{where}.{key}")
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    return kind(**kwargs)


def _vggt_1b() -> VGGTConfig:
    return VGGTConfig()


def _tiny() -> VGGTConfig:
    """The size of the reference vectors' tiny model (about 1 M parameters)."""
    dpt = {
        "dim_in": 96,
        "features": 16,
        "out_channels": (8, 16, 32, 32),
        "intermediate_layer_idx": (1, 2, 4, 5),
    }
    return VGGTConfig(
        img_size=70,
        embed_dim=48,
        aggregator=AggregatorConfig(
            img_size=70,
            embed_dim=48,
            depth=6,
            num_heads=3,
            patch_embed=DinoConfig(img_size=70, embed_dim=48, depth=2, num_heads=3),
        ),
        camera_head=CameraHeadConfig(dim_in=96, trunk_depth=2, num_heads=4),
        depth_head=DPTHeadConfig(**dpt),
        point_head=DPTHeadConfig(output_dim=4, activation="inv_log", **dpt),
        track_head=TrackHeadConfig(
            feature_extractor=DPTHeadConfig(
                output_dim=16, pos_embed=False, feature_only=True, down_ratio=2, **dpt
            ),
            tracker=TrackerConfig(corr_levels=3, corr_radius=2, latent_dim=16, hidden_size=32, depth=2),
        ),
    )


def _pick(block: dict[str, Any], kind: type, rename: dict[str, str] | None = None) -> dict[str, Any]:
    names = {f.name for f in dataclasses.fields(kind)}
    rename = rename or {}
    out = {}
    for key, value in block.items():
        key = rename.get(key, key)
        if key in names and (kind, key) not in _NESTED:
            out[key] = tuple(value) if isinstance(value, list) else value
    return out


def _block(cfg: dict[str, Any], name: str) -> dict[str, Any] | None:
    """A sub-block, accepting the ``"<name> (replaced)"`` spelling of the reference JSON."""
    for key, value in cfg.items():
        if key == name or key.startswith(name + " "):
            return value
    return None


def _from_reference(cfg: dict[str, Any]) -> VGGTConfig:
    agg_block = cfg["aggregator"]
    vit_block = cfg.get("patch_embed_vit") or {}
    dino = (
        DinoConfig(**_pick(vit_block, DinoConfig))
        if vit_block
        else DinoConfig(
            img_size=agg_block["img_size"],
            patch_size=agg_block["patch_size"],
            embed_dim=agg_block["embed_dim"],
        )
    )
    aggregator = AggregatorConfig(**_pick(agg_block, AggregatorConfig), patch_embed=dino)

    camera = None
    if cfg.get("camera_head"):
        camera = CameraHeadConfig(
            **_pick(cfg["camera_head"], CameraHeadConfig, {"forward_num_iterations": "num_iterations"})
        )
    depth = DPTHeadConfig(**_pick(cfg["depth_head"], DPTHeadConfig)) if cfg.get("depth_head") else None
    point = DPTHeadConfig(**_pick(cfg["point_head"], DPTHeadConfig)) if cfg.get("point_head") else None

    track = None
    track_block = cfg.get("track_head")
    if track_block:
        head = _block(track_block, "TrackHead") or {}
        fe_block = _block(track_block, "feature_extractor")
        tr_block = _block(track_block, "tracker")
        if fe_block is None:
            fe_block = {
                "dim_in": head["dim_in"],
                "patch_size": head.get("patch_size", 14),
                "features": head.get("features", 128),
                "feature_only": True,
                "down_ratio": head.get("stride", 2),
                "pos_embed": False,
            }
        feature_extractor = DPTHeadConfig(**_pick(fe_block, DPTHeadConfig))
        feature_extractor.output_dim = feature_extractor.features
        if tr_block is None:
            tr_block = {
                k: head[k] for k in ("stride", "corr_levels", "corr_radius", "hidden_size") if k in head
            }
            tr_block["latent_dim"] = head.get("features", 128)
            tr_block["predict_conf"] = head.get("predict_conf", True)
        track = TrackHeadConfig(
            feature_extractor=feature_extractor,
            tracker=TrackerConfig(**_pick(tr_block, TrackerConfig)),
            iters=head.get("iters", 4),
        )
    return VGGTConfig(
        img_size=cfg.get("img_size", aggregator.img_size),
        patch_size=cfg.get("patch_size", aggregator.patch_size),
        embed_dim=cfg.get("embed_dim", aggregator.embed_dim),
        aggregator=aggregator,
        camera_head=camera,
        depth_head=depth,
        point_head=point,
        track_head=track,
    )
