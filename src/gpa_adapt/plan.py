"""Analytic memory plan of one training step (parameters, gradients, optimizer state, activations).

``plan_memory(config, ["aggregator.global_blocks.*", "camera_head*"], window=10, image_hw=(154, 518),
checkpointing=True)`` answers "will this recipe fit on my GPU?" without allocating anything. The
inference counterpart (``plan_inference_memory``, ``max_inference_window``, ``parse_memory``) lives
in :mod:`gpa_adapt.plan_inference` and is re-exported here; a recipe's plan and the budget search
are in :mod:`gpa_adapt.plan_fit`.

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
  (``VGGTConfig.head_layers``) are alive at the end of the forward, and so is what the GPA loss keeps
  (full-resolution maps per frame, per pair and per grouping cell; :func:`loss_activation_bytes`).
  The paper's ``cycle`` term runs the network a second time on the time-reversed window: that pass
  is whole until its depth output is dropped, then keeps all but its dense heads next to the loss
  (``time-reversed pass``). In ``bf16-mixed`` the CUDA autocast dtypes are assumed (linears and
  SDPA in bf16, LayerNorms and the residual stream in fp32, heads in fp32) plus bf16 copies of the
  weights that take part in backward.

The optimizer step adds a transient while gradients and both moments are alive: AdamW's
``sqrt(exp_avg_sq)``. Without a GPU (single-tensor AdamW, torch's default on a CPU) that is two
temporaries of the largest trainable parameter; on CUDA (multi-tensor "foreach") one temporary of
the largest parameter group, e.g. 2.3 GiB for the ``kitti`` recipe's 0.1x-rate aggregator group.
``GPAModule`` frees a step's gradients right after the optimizer has used them, so they are never
alive through the next forward.

``total`` is the sum of the parts (an upper bound: in a real step the activations are freed while
the gradients fill up); ``peak`` is ``parameters + optimizer_state + max(activations, gradients +
optimizer_step, gradients + held_in_backward)``, the steady-state high-water mark. With the
time-reversed pass, autograd runs that (later) graph's backward first: it fills every gradient
while the first pass's activations are all still alive (``held_in_backward``). Measured on
VGGT-1B (``benchmarks/real_size.py``, kitti recipe, fp32 on a CPU, window 2 at 154x518): the
activations at the end of the forward within 1 % and the step's peak (at the end of its backward)
within 1 %; the small networks of ``tests/test_plan.py`` within 35 % (their narrow DPT heads are
overestimated).
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field

import torch

from gpa_adapt.adapt.params import trainable_parameters
from gpa_adapt.backbone.config import VGGTConfig
from gpa_adapt.errors import ConfigError
from gpa_adapt.losses.sampling import PairSet
from gpa_adapt.plan_activations import block_activation_bytes, dpt_activation_bytes, loss_activation_bytes
from gpa_adapt.plan_inference import (
    InferencePlan,
    max_inference_window,
    parse_memory,
    plan_inference_memory,
)

__all__ = [
    "InferencePlan",
    "LossShape",
    "MemoryPlan",
    "block_activation_bytes",
    "dpt_activation_bytes",
    "max_inference_window",
    "optimizer_step_bytes",
    "parameter_table",
    "parse_memory",
    "plan_inference_memory",
    "plan_memory",
]


PRECISIONS = ("bf16-mixed", "16-mixed", "32-true")
OPTIMIZERS = {"adamw": 2, "adam": 2, "sgd": 0, "sgd-momentum": 1}
_FP32 = 4
_BLOCK_UNITS = ("aggregator.patch_embed.blocks.", "aggregator.frame_blocks.", "aggregator.global_blocks.")


@dataclass(frozen=True)
class LossShape:
    """What the loss's memory depends on, per window: the (target, source) ``pairs``, the
    ``group_cells`` of their per-target grouping (``PairSet.group_pairs.numel()``) and the image
    ``levels`` the reconstruction runs on (1 + ``loss.blur_sigmas``), each held for backward."""

    pairs: int
    group_cells: int
    levels: int = 1

    @classmethod
    def of(cls, pair_set: PairSet, levels: int = 1) -> LossShape:
        """From the loss's :class:`~gpa_adapt.losses.sampling.PairSet` of a window."""
        return cls(pair_set.num_pairs, int(pair_set.group_pairs.numel()), levels)


@dataclass(frozen=True)
class MemoryPlan:
    """Bytes of one training step; ``breakdown`` splits ``activations`` by unit.

    ``device`` and ``precision`` are what the plan assumed (``notes`` says why, e.g. how
    ``trainer.precision: auto`` was resolved).
    """

    parameters: int
    gradients: int
    optimizer_state: int
    activations: int
    trainable_parameters: int
    total_parameters: int
    breakdown: dict[str, int] = field(default_factory=dict)
    optimizer_step: int = 0
    device: str = "cuda"
    precision: str = "bf16-mixed"
    notes: tuple[str, ...] = ()
    held_in_backward: int = 0

    @property
    def total(self) -> int:
        """Sum of all parts (upper bound of the peak)."""
        return (
            self.parameters + self.gradients + self.optimizer_state + self.optimizer_step + self.activations
        )

    @property
    def working_set(self) -> int:
        """What a step adds on top of parameters and optimizer state:
        ``max(activations, gradients + optimizer_step, gradients + held_in_backward)``.

        Backward frees saved activations while it fills the gradients, so the two barely add up,
        except for ``held_in_backward``: with a time-reversed pass, whose backward runs first and
        fills the gradients while the first pass's activations wait.
        """
        return max(
            self.activations,
            self.gradients + self.optimizer_step,
            self.gradients + self.held_in_backward,
        )

    @property
    def peak(self) -> int:
        """Steady-state high-water mark ``parameters + optimizer_state + working_set``."""
        return self.parameters + self.optimizer_state + self.working_set

    def format(self) -> str:
        """A small fixed-width table in GiB, after the device and precision it assumes."""
        rows = [
            ("parameters", self.parameters),
            ("gradients", self.gradients),
            ("optimizer state", self.optimizer_state),
            ("optimizer step", self.optimizer_step),
            ("activations", self.activations),
            *([("held in backward", self.held_in_backward)] if self.held_in_backward else []),
            ("total (sum)", self.total),
            ("working set", self.working_set),
            ("peak (estimate)", self.peak),
        ]
        lines = [
            f"training step on {self.device}, {self.precision}"
            + "".join(f"\n  {note}" for note in self.notes),
            f"trainable parameters: {self.trainable_parameters:,} of {self.total_parameters:,}",
            f"{'part':<18}{'GiB':>10}",
        ]
        lines += [f"{name:<18}{value / 2**30:>10.3f}" for name, value in rows]
        top = sorted(self.breakdown.items(), key=lambda kv: -kv[1])[:6]
        if top:
            lines.append("largest activation units: " + ", ".join(f"{k} {v / 2**30:.3f}" for k, v in top))
        if self.device == "cpu":
            lines.append(CPU_RSS_NOTE)
        return "\n".join(lines)


CPU_RSS_NOTE = (
    "(tensor bytes; a CPU run's RSS adds the Python runtime, about 0.4 GiB, and the freed blocks glibc\n"
    " keeps in its heap: MALLOC_MMAP_THRESHOLD_=65536 returns them; see benchmarks/real_size.py)"
)
"""What a CPU plan says about RSS: the plan counts tensors; glibc's dynamic mmap threshold (raised
to the largest block freed, up to 32 MiB) keeps freed activations and gradients in the heap, which
measured 1.7 GiB above a 1.6 GiB tensor peak on a width-384 network (0.3 GiB with the setting)."""


def optimizer_step_bytes(optimizer: str, device: str, group_sizes: list[int], largest_parameter: int) -> int:
    """Transient bytes of one optimizer step on top of gradients and state (see the module docstring)."""
    if optimizer not in ("adamw", "adam") or not group_sizes:
        return 0
    if device == "cuda":
        return _FP32 * max(group_sizes)  # foreach: sqrt(exp_avg_sq) of a whole group
    return 2 * _FP32 * largest_parameter  # single tensor: sqrt(exp_avg_sq) and its quotient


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


def parameter_table(config: VGGTConfig) -> dict[str, tuple[int, bool]]:
    """``{name: (numel, requires_grad)}`` of a meta-device model (cached per config)."""
    return _parameters_of(json.dumps(config.to_dict(), sort_keys=True))


_parameters = parameter_table  # the rehearsal running now imports the old name


def _trainable_names(config: VGGTConfig, train: tuple[str, ...], frozen: tuple[str, ...]) -> frozenset[str]:
    """Names the globs train (cached: a budget search plans the same recipe many times)."""
    return _trainable_of(json.dumps(config.to_dict(), sort_keys=True), train, frozen)


@functools.lru_cache(maxsize=64)
def _trainable_of(config_json: str, train: tuple[str, ...], frozen: tuple[str, ...]) -> frozenset[str]:
    params = _parameters_of(config_json)
    return frozenset(n for n in trainable_parameters(params, train, frozen) if params[n][1])


@functools.lru_cache(maxsize=16)
def _parameters_of(config_json: str) -> dict[str, tuple[int, bool]]:
    from gpa_adapt.backbone.vggt import build_vggt

    with torch.device("meta"):
        model = build_vggt(VGGTConfig.from_dict(json.loads(config_json)))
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
    device: str = "cuda",
    optimizer_groups: list[list[str]] | None = None,
    notes: tuple[str, ...] = (),
    loss: LossShape | None = None,
    reverse_pass: bool = False,
    loss_hw: tuple[int, int] | None = None,
) -> MemoryPlan:
    """Predict the memory of one training step on ``batch_size`` windows of ``window`` frames.

    ``trainable`` are glob patterns over module or parameter names (``"aggregator.global_blocks.*"``,
    ``"camera_head*"``, ``"depth_head"``); ``frozen`` patterns are taken back out (a recipe's
    ``freeze.train`` / ``freeze.freeze``). A pattern matching nothing is a :class:`ConfigError`.
    The track head's parameters are counted, its activations are not (the GPA objective never runs it).
    ``device`` (``cuda`` or ``cpu``) picks the optimizer's implementation (:func:`optimizer_step_bytes`);
    ``optimizer_groups`` are the parameter names of each optimizer group (default: one group).
    ``loss`` adds what the GPA objective keeps for backward (:func:`loss_activation_bytes`; None:
    the network alone, as ``tests/test_plan.py`` measures it). ``reverse_pass``: the loss also runs
    the network on the time-reversed window (``GPALoss.requires`` has ``poses_reverse``: the
    ``cycle`` term of the paper's objective). ``loss_hw``: the size the loss runs at when it is not
    the network's (``data.loss_scale``; default ``image_hw``).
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
    params = parameter_table(config)
    trainable_names = _trainable_names(config, tuple(trainable), tuple(frozen))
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
    unit_sizes: dict[str, int] = {}
    for name, (count, _) in params.items():
        unit = _unit_of(name, config)
        unit_sizes[unit] = unit_sizes.get(unit, 0) + count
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
        grad_flow_params += unit_sizes.get(unit, 0)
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
    first_pass = sum(v for k, v in breakdown.items() if k != "checkpoint recompute")
    if loss is not None:
        breakdown["loss"] = loss.levels * loss_activation_bytes(
            window, loss.pairs, loss.group_cells, loss_hw or image_hw, batch_size
        )
    held_in_backward = 0
    if reverse_pass:
        # the time-reversed forward, whole until its depth is dropped, then without the dense heads
        # next to the loss; its backward runs first and fills every gradient while the first pass's
        # activations are still alive
        dense = sum(breakdown.get(h, 0) for h in ("depth_head", "point_head"))
        loss_bytes = breakdown.get("loss", 0)
        breakdown["time-reversed pass"] = max(first_pass, first_pass - dense + loss_bytes) - loss_bytes
        held_in_backward = first_pass
    activations = sum(breakdown.values())
    if mixed:
        activations += 2 * grad_flow_params  # bf16 weight casts saved for backward
        breakdown["bf16 weight copies"] = 2 * grad_flow_params
    groups = optimizer_groups if optimizer_groups is not None else [sorted(trainable_names)]
    group_sizes = [sum(params[n][0] for n in group if n in trainable_names) for group in groups]
    largest = max((params[n][0] for n in trainable_names), default=0)
    return MemoryPlan(
        parameters=_FP32 * total_params,
        gradients=_FP32 * trainable_count,
        optimizer_state=_FP32 * OPTIMIZERS[optimizer] * trainable_count,
        activations=int(activations),
        trainable_parameters=trainable_count,
        total_parameters=total_params,
        breakdown=breakdown,
        optimizer_step=optimizer_step_bytes(optimizer, device, group_sizes, largest),
        device=device,
        precision=precision,
        notes=tuple(notes),
        held_in_backward=int(held_in_backward),
    )
