"""Analytic peak memory of one no-grad inference window, and the longest window that fits.

``plan_inference_memory(VGGTConfig.preset("vggt-1b"), window=100, image_hw=(154, 518),
precision="bf16-mixed")`` predicts the high-water mark of ``VGGT.forward`` under ``torch.no_grad``
without allocating anything; :func:`max_inference_window` inverts it for a memory budget.

Model (checked against profiler-counted CPU peaks in ``tests/test_plan_inference.py``):

* ``weights``: every parameter in fp32 (``VGGT.forward`` turns autocast's weight-cast cache off
  without grad, so no bf16 copies are kept; each cast is freed after its one use).
* ``inputs``: the fp32 images ``(B, S, 3, H, W)`` (the DPT heads read them at the end).
* ``kept layers``: the aggregator outputs ``(B, S, P, 2*dim)`` (fp32 residual stream in both
  precisions) of the layers the heads read (:meth:`VGGT.head_layers`), or all ``depth`` with
  ``keep_all_layers=True`` (the behaviour before the lean path).
* the largest transient, whichever is larger: (a) the last global block's working set on all
  ``S * P`` tokens while the earlier kept layers and the RoPE cos/sin tables are stored (see
  :func:`block_inference_bytes`; or a DINOv2 block plus the normalised images, if larger), or
  (b) a DPT head on one frame chunk
  (``frames_chunk_size``, see :func:`dpt_inference_bytes`) while every kept layer and the outputs
  of the heads are stored.

``peak = weights + inputs + max(aggregator stage, heads stage)``; ``working_set`` is the part above
weights and inputs, the number the CPU tests compare with a measured increment.
"""

from __future__ import annotations

import functools
import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar

import torch

from gpa_adapt.backbone.config import DPTHeadConfig, VGGTConfig
from gpa_adapt.errors import ConfigError

__all__ = [
    "InferencePlan",
    "block_inference_bytes",
    "dpt_inference_bytes",
    "format_bytes",
    "inference_plan_report",
    "max_inference_window",
    "measured_peak_bytes",
    "normalise_precision",
    "parse_memory",
    "plan_inference_memory",
]

T = TypeVar("T")
_FP32 = 4
_PRECISION_ALIASES = {
    "bf16": "bf16-mixed",
    "bf16-mixed": "bf16-mixed",
    "fp32": "32-true",
    "32": "32-true",
    "32-true": "32-true",
}
_UNITS = {
    "": 1,
    "b": 1,
    "kb": 10**3,
    "mb": 10**6,
    "gb": 10**9,
    "tb": 10**12,
    "kib": 2**10,
    "mib": 2**20,
    "gib": 2**30,
    "tib": 2**40,
}


def parse_memory(text: str) -> int:
    """``"80GiB"``, ``"24GB"``, ``"512MiB"``, ``"1.5 TiB"`` or a plain byte count -> bytes.

    GB/MB are powers of ten, GiB/MiB powers of two (case does not matter).
    """
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([a-zA-Z]*)\s*", str(text))
    unit = match.group(2).lower() if match else None
    if match is None or unit not in _UNITS:
        raise ConfigError(
            f"memory size {text!r} is not understood; expected a number with a unit such as "
            "80GiB, 24GB or 512MiB (units: B, KB, MB, GB, TB, KiB, MiB, GiB, TiB)"
        )
    value = float(match.group(1)) * _UNITS[unit]
    if value <= 0:
        raise ConfigError(f"memory size {text!r} must be positive")
    return int(value)


def format_bytes(value: int) -> str:
    """``"21.15 GB (19.70 GiB)"``: both conventions, since vendors and tools disagree."""
    return f"{value / 1e9:.2f} GB ({value / 2**30:.2f} GiB)"


@dataclass(frozen=True)
class InferencePlan:
    """Predicted bytes of one no-grad forward; ``breakdown`` names the largest transient's parts."""

    window: int
    image_hw: tuple[int, int]
    precision: str
    kept_layers: tuple[int, ...]
    weights: int
    inputs: int
    kept_outputs: int
    aggregator_stage: int
    heads_stage: int
    breakdown: dict[str, int] = field(default_factory=dict)

    @property
    def working_set(self) -> int:
        """Bytes above weights and inputs at the high-water mark."""
        return max(self.aggregator_stage, self.heads_stage)

    @property
    def peak(self) -> int:
        """``weights + inputs + working_set``."""
        return self.weights + self.inputs + self.working_set

    @property
    def bottleneck(self) -> str:
        """Which stage sets the peak: ``"global attention block"`` or ``"DPT head chunk"``."""
        return "global attention block" if self.aggregator_stage >= self.heads_stage else "DPT head chunk"

    def format(self) -> str:
        """A few lines: the inputs of the plan, the parts in GB and GiB, and the predicted peak."""
        height, width = self.image_hw
        layers = ", ".join(str(i) for i in self.kept_layers)
        lines = [
            f"inference window {self.window} frames at {height}x{width}, {self.precision}, no grad",
            f"kept aggregator layers: {layers} ({len(self.kept_layers)})",
            f"{'part':<26}{'GB':>9}{'GiB':>9}",
        ]
        rows = [
            ("weights", self.weights),
            ("inputs", self.inputs),
            ("kept layer outputs", self.kept_outputs),
            ("aggregator stage", self.aggregator_stage),
            ("heads stage", self.heads_stage),
        ]
        lines += [f"{name:<26}{value / 1e9:>9.2f}{value / 2**30:>9.2f}" for name, value in rows]
        lines.append(f"{'peak (estimate)':<26}{self.peak / 1e9:>9.2f}{self.peak / 2**30:>9.2f}")
        lines.append(f"peak set by: {self.bottleneck}")
        return "\n".join(lines)


def block_inference_bytes(tokens: int, dim: int, hidden: int, *, mixed: bool) -> int:
    """High-water mark of one pre-norm block (QK-norm, RoPE) on ``tokens`` tokens under no_grad.

    Counts the block's input, which stays referenced by the caller. fp32, in ``dim``-wide words per
    token: attention half ``x, LN1(x), qkv (3), q, k (normed), q, k (rotated), SDPA out, merged
    heads, proj`` = 10; MLP half ``x, x + attn, LN2`` (3) plus ``fc1, GELU`` (2 ``hidden``). Under
    bf16 autocast the linears and SDPA write bf16 while the LayerNorms, QK-norm, RoPE and the
    residual stream stay fp32.
    """
    if mixed:
        attention = _FP32 * 5 * dim + 2 * (3 * dim + 3 * dim)  # x, LN1, q/k normed+rotated | qkv, sdpa io
        mlp = _FP32 * 3 * dim + 2 * (dim + 2 * hidden)  # x, x1, LN2 | bf16 LN2 cast, fc1, GELU
    else:
        attention = _FP32 * 10 * dim
        mlp = _FP32 * (3 * dim + 2 * hidden)
    return tokens * max(attention, mlp)


def dpt_inference_bytes(
    cfg: DPTHeadConfig, frames: int, grid_hw: tuple[int, int], image_hw: tuple[int, int]
) -> int:
    """High-water mark of a DPT head on ``frames`` frames under no_grad (fp32, the heads' dtype).

    Per frame: the four resized tap maps, then the larger of the RefineNet stage (features at 4x
    and 8x the patch grid) and the output stage at ``H/down x W/down`` (two ``features/2`` maps and
    the 32-channel conv + ReLU); plus the chunk-independent uv position embedding of that size.
    """
    grid_h, grid_w = grid_hw
    n = grid_h * grid_w
    coarse = math.ceil(grid_h / 2) * math.ceil(grid_w / 2)
    oc, feats = cfg.out_channels, cfg.features
    full = (image_hw[0] // cfg.down_ratio) * (image_hw[1] // cfg.down_ratio)
    conv1_out = feats if cfg.feature_only else feats // 2
    taps = 16 * n * oc[0] + 4 * n * oc[1] + n * oc[2] + coarse * oc[3]
    laterals = feats * (16 * n + 4 * n + n + coarse)
    refine = laterals + feats * (2 * 16 * n + 2 * 64 * n)  # RCU + upsample + out_conv at 16n / 64n
    output = conv1_out * 64 * n + conv1_out * full  # output_conv1 result and its interpolation
    if cfg.pos_embed:
        output = max(output, 2 * conv1_out * full)
    if not cfg.feature_only:
        output = max(output, (conv1_out + 2 * 32) * full)
    per_frame = taps + max(refine, output)
    shared = conv1_out * full if cfg.pos_embed else 0  # the embedding, computed once per chunk
    return _FP32 * (frames * per_frame + shared)


def _head_output_bytes(cfg: DPTHeadConfig, frames: int, image_hw: tuple[int, int]) -> int:
    full = (image_hw[0] // cfg.down_ratio) * (image_hw[1] // cfg.down_ratio)
    channels = cfg.features if cfg.feature_only else cfg.output_dim
    return _FP32 * frames * channels * full


def _parameter_count(config: VGGTConfig) -> int:
    """Parameters of a meta-device model (cached per config)."""
    return _count_of(json.dumps(config.to_dict(), sort_keys=True))


@functools.lru_cache(maxsize=16)
def _count_of(config_json: str) -> int:
    from gpa_adapt.backbone.vggt import build_vggt

    with torch.device("meta"):
        model = build_vggt(VGGTConfig.from_dict(json.loads(config_json)))
    return sum(p.numel() for p in model.parameters())


def measured_peak_bytes(fn: Callable[[], T]) -> tuple[T, int]:
    """Run ``fn()`` and return its result and the CPU allocator's high-water mark above the start.

    Counts every tensor allocation and free that the PyTorch profiler reports (``profile_memory``),
    so the number is the bytes of tensors alive at the worst moment -- not the process RSS, which
    malloc and the page cache make noisy. CPU only (CUDA has ``torch.cuda.max_memory_allocated``).
    """
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        result = fn()
    events = [e for e in prof.profiler.kineto_results.events() if e.name() == "[memory]"]
    alive = peak = 0
    for event in sorted(events, key=lambda e: e.start_ns()):
        alive += event.nbytes()
        peak = max(peak, alive)
    return result, peak


def normalise_precision(precision: str) -> str:
    """``bf16`` / ``bf16-mixed`` -> ``bf16-mixed``; ``fp32`` / ``32`` / ``32-true`` -> ``32-true``."""
    if precision not in _PRECISION_ALIASES:
        raise ConfigError(
            f"inference plan precision {precision!r} unknown; expected one of {sorted(_PRECISION_ALIASES)}"
        )
    return _PRECISION_ALIASES[precision]


def plan_inference_memory(
    config: VGGTConfig,
    window: int,
    image_hw: tuple[int, int],
    precision: str = "bf16-mixed",
    *,
    batch_size: int = 1,
    keep_all_layers: bool = False,
    frames_chunk_size: int | None = None,
) -> InferencePlan:
    """Predict the peak of ``VGGT.forward`` on ``batch_size`` windows of ``window`` frames, no grad.

    ``frames_chunk_size`` overrides the DPT heads' own ``frames_chunk_size`` (``0``: one chunk).
    ``keep_all_layers`` plans the full path (every aggregator layer stored).
    """
    precision = normalise_precision(precision)
    if window < 1 or batch_size < 1:
        raise ConfigError(f"inference plan needs window >= 1 and batch_size >= 1, got {window}, {batch_size}")
    agg = config.aggregator
    patch = agg.patch_size
    height, width = image_hw
    if height <= 0 or width <= 0 or height % patch or width % patch:
        raise ConfigError(
            f"inference plan image size {height}x{width} is not a multiple of the patch size {patch}"
        )
    mixed = precision == "bf16-mixed"
    grid = (height // patch, width // patch)
    frames = batch_size * window
    tokens = frames * (1 + agg.num_register_tokens + grid[0] * grid[1])
    layer_bytes = _FP32 * tokens * 2 * agg.embed_dim
    kept = tuple(range(agg.depth)) if keep_all_layers else config.head_layers()
    weights = _FP32 * _parameter_count(config)
    inputs = _FP32 * frames * 3 * height * width

    block = block_inference_bytes(tokens, agg.embed_dim, int(agg.embed_dim * agg.mlp_ratio), mixed=mixed)
    before_last = sum(1 for i in kept if i < agg.depth - 1)
    dino = agg.patch_embed
    dino_tokens = frames * (1 + dino.num_register_tokens + grid[0] * grid[1])
    embed_stage = inputs + block_inference_bytes(  # normalised images + a DINOv2 block
        dino_tokens, dino.embed_dim, int(dino.embed_dim * dino.mlp_ratio), mixed=mixed
    )
    head_dim = agg.embed_dim // agg.num_heads
    rope_tables = 2 * _FP32 * head_dim * (tokens + tokens // frames)  # cos, sin: global and frame grids
    aggregator_stage = max(before_last * layer_bytes + block + rope_tables, embed_stage)
    breakdown = {
        "global block working set": block,
        "kept layers before the last": before_last * layer_bytes,
        "RoPE tables": rope_tables,
        "embedder stage": embed_stage,
    }

    heads_stage = len(kept) * layer_bytes
    outputs = 0
    largest_head = 0
    dpts = [config.depth_head, config.point_head]
    for head in dpts:
        if head is None:
            continue
        chunk = head.frames_chunk_size if frames_chunk_size is None else frames_chunk_size
        per_chunk = window if not chunk or chunk >= window else chunk
        working = dpt_inference_bytes(head, batch_size * per_chunk, grid, image_hw)
        out = _head_output_bytes(head, frames, image_hw)
        largest_head = max(largest_head, outputs + working + 2 * out)  # chunk parts + their concatenation
        outputs += out
    heads_stage += largest_head
    breakdown["largest DPT head"] = largest_head
    return InferencePlan(
        window=window,
        image_hw=(height, width),
        precision=precision,
        kept_layers=kept,
        weights=weights,
        inputs=inputs,
        kept_outputs=len(kept) * layer_bytes,
        aggregator_stage=aggregator_stage,
        heads_stage=heads_stage,
        breakdown=breakdown,
    )


def max_inference_window(
    config: VGGTConfig,
    image_hw: tuple[int, int],
    precision: str,
    memory_bytes: int,
    **kwargs: object,
) -> int:
    """Longest ``window`` whose :func:`plan_inference_memory` peak is at most ``memory_bytes``.

    ``0`` when not even one frame fits. Extra keyword arguments go to :func:`plan_inference_memory`.
    """

    def fits(window: int) -> bool:
        return plan_inference_memory(config, window, image_hw, precision, **kwargs).peak <= memory_bytes

    if not fits(1):
        return 0
    low, high = 1, 2
    while fits(high):
        low, high = high, high * 2
        if high > 1 << 24:
            raise ConfigError(f"inference plan: {format_bytes(memory_bytes)} fits more than 16M frames")
    while high - low > 1:
        mid = (low + high) // 2
        low, high = (mid, high) if fits(mid) else (low, mid)
    return low


def inference_plan_report(
    config: VGGTConfig,
    image_hw: tuple[int, int],
    precision: str,
    *,
    window: int | None = None,
    memory_bytes: int | None = None,
    keep_all_layers: bool = False,
) -> str:
    """What ``gpa-adapt plan --inference`` prints: the plan of ``window`` frames, or with
    ``memory_bytes`` the longest window whose predicted peak fits, followed by that window's plan.
    """
    if (window is None) == (memory_bytes is None):
        raise ConfigError("inference plan needs exactly one of a window (--window) or a budget (--memory)")
    kwargs = {"keep_all_layers": keep_all_layers}
    if memory_bytes is None:
        return plan_inference_memory(config, window, image_hw, precision, **kwargs).format()
    longest = max_inference_window(config, image_hw, precision, memory_bytes, **kwargs)
    height, width = image_hw
    head = (
        f"longest window that fits {format_bytes(memory_bytes)} at {height}x{width}, "
        f"{normalise_precision(precision)}: {longest} frames"
    )
    if longest == 0:
        return head + " (the weights and one frame do not fit)"
    return head + "\n" + plan_inference_memory(config, longest, image_hw, precision, **kwargs).format()
