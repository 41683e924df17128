"""Analytic memory plan of one training step (parameters, gradients, optimizer state, activations).

``plan_memory(config, ["aggregator.global_blocks.*", "camera_head*"], window=10, image_hw=(154, 518),
checkpointing=True)`` answers "will this recipe fit on my GPU?" without allocating anything. The
inference counterpart (``plan_inference_memory``, ``max_inference_window``, ``parse_memory``) lives
in :mod:`gpa_adapt.plan_inference` and is re-exported here.

Model of a step (what autograd keeps; verified against measured peaks in ``tests/test_plan.py`` and
``benchmarks/gpu_check.py``):

* parameters: every parameter of a meta-device model, fp32 (the master weights in ``bf16-mixed`` too);
* gradients: fp32, trainable parameters only; optimizer state: AdamW keeps 2 fp32 tensors each;
* activations: nothing for the frozen prefix (every unit that runs before the first trainable one
  builds no graph); from the first trainable unit on, each block keeps the tensors its backward needs
  (table in :func:`block_activation_bytes`). A frozen block after a trainable one still keeps the
  tensors of the input-gradient path (LN inputs, qkv, SDPA q/k/v/out, GELU input); a trainable one
  also keeps the inputs of its linears and LayerScales. With checkpointing a block keeps only its
  input, plus one block's full set while it is recomputed. The DPT heads keep full-resolution maps
  (dominant at 518x518); the aggregator's outputs ``(B, S, P, 2*dim)`` of the layers the heads read
  (``VGGTConfig.head_layers``) are alive at the end of the forward. In ``bf16-mixed`` the CUDA
  autocast dtypes are assumed (linears and SDPA in bf16, LayerNorms and the residual stream in
  fp32, heads in fp32) plus bf16 copies of the weights that take part in backward.

``total`` is the sum of the four parts (an upper bound: in a real step the activations are freed
while the gradients fill up); ``peak`` is ``parameters + optimizer_state + max(activations,
gradients)``, the steady-state high-water mark (measured CPU peaks of the step itself match
``working_set = max(activations, gradients)`` within about 10 %).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import torch

from gpa_adapt.adapt.params import trainable_parameters
from gpa_adapt.backbone.config import DPTHeadConfig, VGGTConfig
from gpa_adapt.errors import ConfigError
from gpa_adapt.plan_inference import (
    InferencePlan,
    max_inference_window,
    parse_memory,
    plan_inference_memory,
)
from gpa_adapt.recipe import Recipe

__all__ = [
    "InferencePlan",
    "MemoryPlan",
    "block_activation_bytes",
    "dpt_activation_bytes",
    "max_inference_window",
    "parse_memory",
    "plan_inference_memory",
    "plan_memory",
    "plan_recipe",
]

PRECISIONS = ("bf16-mixed", "16-mixed", "32-true")
OPTIMIZERS = {"adamw": 2, "adam": 2, "sgd": 0, "sgd-momentum": 1}
_FP32 = 4
_BLOCK_UNITS = ("aggregator.patch_embed.blocks.", "aggregator.frame_blocks.", "aggregator.global_blocks.")


@dataclass(frozen=True)
class MemoryPlan:
    """Bytes of one training step; ``breakdown`` splits ``activations`` by unit."""

    parameters: int
    gradients: int
    optimizer_state: int
    activations: int
    trainable_parameters: int
    total_parameters: int
    breakdown: dict[str, int] = field(default_factory=dict)

    @property
    def total(self) -> int:
        """Sum of all four parts (upper bound of the peak)."""
        return self.parameters + self.gradients + self.optimizer_state + self.activations

    @property
    def working_set(self) -> int:
        """What a step adds on top of parameters and optimizer state: ``max(activations, gradients)``.

        Backward frees saved activations while it fills the gradients, so the two barely add up.
        """
        return max(self.activations, self.gradients)

    @property
    def peak(self) -> int:
        """Steady-state high-water mark ``parameters + optimizer_state + working_set``."""
        return self.parameters + self.optimizer_state + self.working_set

    def format(self) -> str:
        """A small fixed-width table in GiB."""
        rows = [
            ("parameters", self.parameters),
            ("gradients", self.gradients),
            ("optimizer state", self.optimizer_state),
            ("activations", self.activations),
            ("total (sum)", self.total),
            ("working set", self.working_set),
            ("peak (estimate)", self.peak),
        ]
        lines = [
            f"trainable parameters: {self.trainable_parameters:,} of {self.total_parameters:,}",
            f"{'part':<18}{'GiB':>10}",
        ]
        lines += [f"{name:<18}{value / 2**30:>10.3f}" for name, value in rows]
        top = sorted(self.breakdown.items(), key=lambda kv: -kv[1])[:6]
        if top:
            lines.append("largest activation units: " + ", ".join(f"{k} {v / 2**30:.3f}" for k, v in top))
        return "\n".join(lines)


def block_activation_bytes(
    tokens: int,
    dim: int,
    hidden: int,
    heads: int,
    *,
    qk_norm: bool,
    rope: bool,
    trainable: bool,
    mixed: bool,
) -> int:
    """Bytes one pre-norm attention block keeps for backward on ``tokens`` tokens (all groups together).

    Input-gradient path (kept whenever gradients flow through the block): LN1 input ``x`` (residual
    dtype), the qkv output ``3 dim`` (v and the QK-norm inputs are views of it), fp32 QK-norm inputs
    under autocast, rotated/normalised q and k for SDPA, SDPA output and logsumexp, LN2 input, fc1
    output (GELU input, ``hidden``). Trainable blocks add the inputs of qkv, proj, fc1, fc2 and of both
    LayerScales (proj and fc2 outputs).
    """
    low = 2 if mixed else _FP32
    per_token = _FP32 * dim  # LN1 input (residual stream is fp32)
    per_token += low * 3 * dim  # qkv output
    if qk_norm and mixed:
        per_token += _FP32 * 2 * dim  # fp32 casts of q, k for the QK LayerNorms
    if qk_norm or rope:
        per_token += low * 2 * dim  # new q, k fed to SDPA
    per_token += low * dim + _FP32 * heads  # SDPA output + logsumexp
    per_token += _FP32 * dim  # LN2 input
    per_token += low * hidden  # fc1 output (GELU input)
    if trainable:
        per_token += low * dim  # LN1 output (qkv input)
        per_token += low * dim  # head-merged attention output (proj input)
        per_token += low * dim  # proj output (LayerScale 1 input)
        per_token += low * dim  # LN2 output (fc1 input)
        per_token += low * hidden  # GELU output (fc2 input)
        per_token += low * dim  # fc2 output (LayerScale 2 input)
    return tokens * per_token


def dpt_activation_bytes(
    cfg: DPTHeadConfig, images: int, grid_hw: tuple[int, int], image_hw: tuple[int, int], trainable: bool
) -> int:
    """Bytes a DPT head keeps for backward over ``images`` frames (it always runs in fp32).

    Counts, per frame, the feature maps of the four taps, the RefineNet residual units (two ReLU
    outputs each), the 1x1 ``out_conv`` inputs after each upsampling, the full-resolution head and
    its outputs. Inputs needed only for weight gradients (conv inputs) count when ``trainable``.
    Adds the backward working set at full resolution (gradient of the 32-channel ReLU and of its
    input, alive together while the saved maps still are), which the measured peaks show.
    """
    grid_h, grid_w = grid_hw
    n = grid_h * grid_w
    coarse = math.ceil(grid_h / 2) * math.ceil(grid_w / 2)
    oc, feats = cfg.out_channels, cfg.features
    scale = 1 / cfg.down_ratio
    full = round(image_hw[0] * scale) * round(image_hw[1] * scale)
    always = 0.0
    weights = 4 * n * cfg.dim_in  # normalised taps laid out as maps (projects input)
    weights += n * sum(oc)  # projects output (+pos embed): resize / layer3_rn input
    weights += 16 * n * oc[0] + 4 * n * oc[1] + coarse * oc[3]  # resize outputs: layer_rn inputs
    always += feats * (2 * coarse + 4 * n + 4 * 4 * n + 4 * 16 * n)  # residual conv units
    weights += feats * (n + 4 * n + 16 * n + 64 * n)  # out_conv inputs after each upsampling
    weights += feats * 64 * n  # output_conv1 input
    if not cfg.feature_only:
        weights += feats // 2 * full  # output_conv2[0] input
        always += 32 * full  # ReLU output (also the last conv's input)
        always += 2 * cfg.output_dim * full  # activations and returned value / confidence
        always += 2 * 32 * full  # backward working set at full resolution
    else:
        always += feats * full
    per_frame = always + (weights if trainable else 0)
    return int(_FP32 * per_frame * images)


def _units(config: VGGTConfig) -> list[str]:
    """Module-name prefixes of the computation units in execution order."""
    agg = config.aggregator
    units = ["aggregator.patch_embed.stem"]
    units += [f"aggregator.patch_embed.blocks.{i}" for i in range(agg.patch_embed.depth)]
    units.append("aggregator.tokens")
    size = agg.aa_block_size
    for step in range(agg.depth // size):
        for kind in agg.aa_order:
            units += [f"aggregator.{kind}_blocks.{i}" for i in range(step * size, (step + 1) * size)]
    return units


def _unit_of(name: str, config: VGGTConfig) -> str:
    parts = name.split(".")
    if parts[0] != "aggregator":
        return parts[0]
    if parts[1] in ("frame_blocks", "global_blocks"):
        return ".".join(parts[:3])
    if parts[1] == "patch_embed":
        if parts[2] == "blocks":
            return ".".join(parts[:4])
        if parts[2] == "norm":
            return f"aggregator.patch_embed.blocks.{config.aggregator.patch_embed.depth - 1}"
        return "aggregator.patch_embed.stem"
    return "aggregator.tokens"


def _parameters(config: VGGTConfig) -> dict[str, tuple[int, bool]]:
    from gpa_adapt.backbone.vggt import build_vggt

    with torch.device("meta"):
        model = build_vggt(config)
    return {name: (p.numel(), p.requires_grad) for name, p in model.named_parameters()}


def plan_memory(
    config: VGGTConfig,
    trainable: list[str],
    *,
    window: int,
    image_hw: tuple[int, int],
    batch_size: int = 1,
    precision: str = "bf16-mixed",
    checkpointing: bool = False,
    optimizer: str = "adamw",
    frozen: list[str] | tuple[str, ...] = (),
) -> MemoryPlan:
    """Predict the memory of one training step on ``batch_size`` windows of ``window`` frames.

    ``trainable`` are glob patterns over module or parameter names (``"aggregator.global_blocks.*"``,
    ``"camera_head*"``, ``"depth_head"``); ``frozen`` patterns are taken back out (a recipe's
    ``freeze.train`` / ``freeze.freeze``). A pattern matching nothing is a :class:`ConfigError`.
    The track head's parameters are counted, its activations are not (the GPA objective never runs it).
    """
    if precision not in PRECISIONS:
        raise ConfigError(f"plan precision {precision!r} unknown; expected one of {PRECISIONS}")
    if optimizer not in OPTIMIZERS:
        raise ConfigError(f"plan optimizer {optimizer!r} unknown; expected one of {sorted(OPTIMIZERS)}")
    if window < 1 or batch_size < 1:
        raise ConfigError(f"plan needs window >= 1 and batch_size >= 1, got {window} and {batch_size}")
    agg = config.aggregator
    patch = agg.patch_size
    if image_hw[0] % patch or image_hw[1] % patch:
        raise ConfigError(f"plan image_hw {tuple(image_hw)} is not a multiple of the patch size {patch}")
    params = _parameters(config)
    trainable_names = {n for n in trainable_parameters(params, trainable, frozen) if params[n][1]}
    total_params = sum(c for c, _ in params.values())
    trainable_count = sum(params[n][0] for n in trainable_names)
    trainable_units = {_unit_of(n, config) for n in trainable_names}

    mixed = precision.endswith("-mixed")
    grid = (image_hw[0] // patch, image_hw[1] // patch)
    frames = batch_size * window
    per_frame = agg.num_register_tokens + 1 + grid[0] * grid[1]
    dino_tokens = frames * (1 + agg.patch_embed.num_register_tokens + grid[0] * grid[1])
    breakdown: dict[str, int] = {}
    units = _units(config)
    first = next((i for i, u in enumerate(units) if u in trainable_units), len(units))
    grad_flow_params = 0
    recompute = 0
    for unit in units[first:]:
        is_trainable = unit in trainable_units
        if unit.startswith(_BLOCK_UNITS):
            dino = ".patch_embed." in unit
            dim = agg.patch_embed.embed_dim if dino else agg.embed_dim
            ratio = agg.patch_embed.mlp_ratio if dino else agg.mlp_ratio
            heads = agg.patch_embed.num_heads if dino else agg.num_heads
            tokens = dino_tokens if dino else frames * per_frame
            full = block_activation_bytes(
                tokens,
                dim,
                int(dim * ratio),
                heads,
                qk_norm=agg.patch_embed.qk_norm if dino else agg.qk_norm,
                rope=not dino,
                trainable=is_trainable,
                mixed=mixed,
            )
            if checkpointing:
                recompute = max(recompute, full)
                full = _FP32 * tokens * dim
            breakdown[unit] = full
        elif unit == "aggregator.patch_embed.stem" and is_trainable:
            breakdown[unit] = _FP32 * frames * 3 * image_hw[0] * image_hw[1]
        grad_flow_params += sum(c for n, (c, _) in params.items() if _unit_of(n, config) == unit)
    if recompute:
        breakdown["checkpoint recompute"] = recompute
    kept_layers = len(config.head_layers())  # only the layers the heads read are stored
    breakdown["aggregator outputs"] = _FP32 * kept_layers * frames * per_frame * 2 * agg.embed_dim
    backbone_grad = first < len(units)
    if config.camera_head is not None and (backbone_grad or "camera_head" in trainable_units):
        cam = config.camera_head
        is_trainable = "camera_head" in trainable_units
        per_iter = cam.trunk_depth * block_activation_bytes(
            frames,
            cam.dim_in,
            int(cam.dim_in * cam.mlp_ratio),
            cam.num_heads,
            qk_norm=False,
            rope=False,
            trainable=is_trainable,
            mixed=False,
        )
        breakdown["camera_head"] = cam.num_iterations * (per_iter + 12 * _FP32 * frames * cam.dim_in)
    for name in ("depth_head", "point_head"):
        head = getattr(config, name)
        if head is not None and (backbone_grad or name in trainable_units):
            breakdown[name] = dpt_activation_bytes(head, frames, grid, image_hw, name in trainable_units)
    activations = sum(breakdown.values())
    if mixed:
        activations += 2 * grad_flow_params  # bf16 weight casts saved for backward
        breakdown["bf16 weight copies"] = 2 * grad_flow_params
    return MemoryPlan(
        parameters=_FP32 * total_params,
        gradients=_FP32 * trainable_count,
        optimizer_state=_FP32 * OPTIMIZERS[optimizer] * trainable_count,
        activations=int(activations),
        trainable_parameters=trainable_count,
        total_parameters=total_params,
        breakdown=breakdown,
    )


def plan_recipe(recipe: Recipe, *, preset: str | None = None) -> MemoryPlan:
    """:func:`plan_memory` of a recipe's training step: its trainable set, window, size and precision.

    The network is the named ``preset`` (``vggt-1b``, ``tiny``) or the recipe's ``backbone.source``,
    whose config is read from the checkpoint header (no weights are loaded).
    """
    from gpa_adapt.adapt.network import GPA_HEADS, resolve_source
    from gpa_adapt.backbone import read_checkpoint_config

    source = recipe.backbone.source
    if preset is None and isinstance(source, str) and source.startswith("preset:"):
        preset = source.split(":", 1)[1]
    if preset is not None:
        config = VGGTConfig.preset(preset).with_heads(GPA_HEADS)
    else:
        path = resolve_source(source)
        if not Path(path).exists():
            raise ConfigError(
                f"backbone.source {source!r} does not exist; point it at your checkpoint or plan for a "
                "named architecture with --preset vggt-1b"
            )
        config = read_checkpoint_config(path)
        config = config.with_heads([h for h in GPA_HEADS if h in config.heads])
    size = recipe.data.resize if isinstance(recipe.data.resize, list | tuple) else recipe.eval.resize
    if not size:
        raise ConfigError("the recipe sets no data.resize [H, W]; add data.resize=[154,518] to plan")
    return plan_memory(
        config,
        list(recipe.freeze.train),
        frozen=list(recipe.freeze.freeze),
        window=int(recipe.data.window),
        image_hw=(int(size[0]), int(size[1])),
        batch_size=int(recipe.data.batch_size),
        precision=str(recipe.trainer.precision or "32-true"),
        checkpointing=bool(recipe.optim.activation_checkpointing),
    )
