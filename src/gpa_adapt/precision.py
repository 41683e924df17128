"""The precision a run actually uses: ``trainer.precision: auto`` resolved for the hardware, and one
warning, with the measured cost, when bf16 autocast is slower than fp32 on this CPU.

bf16 autocast pays on GPUs with bf16 units (Ampere and later) and on CPUs with native bf16 matmuls
(AVX512-BF16, AMX); elsewhere the CPU emulates them, and a VGGT-1B forward can run several times
slower than in fp32 (5.5x was measured on a 2-core CPU without them). ``auto`` therefore means
``bf16-mixed`` on a bf16 GPU, ``16-mixed`` on an older GPU, ``bf16-mixed`` on a CPU that reports
native bf16 and ``32-true`` everywhere else (a rule of the hardware, not of a timing, so the same
machine always makes the same choice). A bf16 precision on a CPU, asked for or chosen by ``auto``,
is measured once per process (:func:`cpu_bf16_cost`: a VGGT-width block, forward and backward, in
both precisions, about a second) and a slowdown beyond timing noise is logged once with the numbers
and the way out.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

__all__ = [
    "AUTO",
    "LIGHTNING_PRECISIONS",
    "Bf16Cost",
    "cpu_bf16_cost",
    "cpu_has_native_bf16",
    "device_of_accelerator",
    "inference_autocast",
    "resolve_precision",
    "run_precision",
    "warn_if_bf16_is_slow",
]

logger = logging.getLogger(__name__)

AUTO = "auto"
#: The precision values ``lightning.Trainer`` accepts (strings as a recipe writes them), and ``auto``.
LIGHTNING_PRECISIONS = (
    "bf16-mixed",
    "16-mixed",
    "32-true",
    "64-true",
    "bf16-true",
    "16-true",
    "bf16",
    "16",
    "32",
    "64",
    "transformer-engine",
    "transformer-engine-float16",
)
_BF16 = ("bf16-mixed", "bf16-true", "bf16")
_SLOWER = 1.25  # a bf16 slowdown above this is reported (timing noise on a busy CPU stays below it)


@dataclass(frozen=True)
class Bf16Cost:
    """Seconds of the same block in fp32 and under bf16 autocast on this CPU."""

    fp32_seconds: float
    bf16_seconds: float
    native: bool

    @property
    def slowdown(self) -> float:
        """``bf16_seconds / fp32_seconds`` (above 1: bf16 is slower)."""
        return self.bf16_seconds / self.fp32_seconds

    def describe(self) -> str:
        """One clause: the measurement and whether the CPU reports native bf16."""
        kind = "with" if self.native else "without"
        return (
            f"a VGGT-width block (forward + backward) took {self.bf16_seconds * 1e3:.0f} ms under bf16 "
            f"autocast against {self.fp32_seconds * 1e3:.0f} ms in fp32 ({self.slowdown:.2f}x) on this CPU "
            f"({kind} native bf16: AVX512-BF16 / AMX)"
        )


def cpu_has_native_bf16() -> bool:
    """Whether the CPU reports AVX512-BF16 or AMX-BF16 (False when torch cannot tell)."""
    try:
        caps = torch._C._cpu._get_cpu_capability()
    except (AttributeError, RuntimeError):
        return False
    return bool(caps.get("avx512_bf16") or caps.get("amx_bf16"))


@functools.cache
def cpu_bf16_cost(tokens: int = 128, width: int = 1024, heads: int = 16) -> Bf16Cost:
    """Time one pre-norm attention + MLP block of VGGT-1B's width, forward and backward, best of 2.

    Runs on this thread count with a private generator (the global random state is untouched);
    cached, so a process measures once.
    """
    generator = torch.Generator().manual_seed(0)

    def param(*shape: int) -> torch.Tensor:
        return (torch.randn(*shape, generator=generator) * 0.02).requires_grad_()

    x = torch.randn(1, tokens, width, generator=generator)
    qkv, proj = param(3 * width, width), param(width, width)
    fc1, fc2 = param(4 * width, width), param(width, 4 * width)
    weights = (qkv, proj, fc1, fc2)

    def block() -> None:
        h = F.layer_norm(x, (width,))
        q, k, v = F.linear(h, qkv).view(1, tokens, 3, heads, width // heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(1, tokens, width)
        y = x + F.linear(a, proj)
        y = y + F.linear(F.gelu(F.linear(F.layer_norm(y, (width,)), fc1)), fc2)
        y.float().square().mean().backward()
        for w in weights:
            w.grad = None

    def best(bf16: bool) -> float:
        times = []
        for _ in range(2):
            start = time.perf_counter()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                block()
            times.append(time.perf_counter() - start)
        return min(times)

    best(False)  # warm-up: kernels and allocations
    best(True)
    return Bf16Cost(best(False), best(True), cpu_has_native_bf16())


def device_of_accelerator(accelerator: str | None) -> str:
    """``cpu``, ``cuda`` or another device type for a Trainer ``accelerator`` (None/auto: this machine)."""
    name = str(accelerator or AUTO).lower()
    if name == AUTO:
        return "cuda" if torch.cuda.is_available() else "cpu"
    return "cuda" if name == "gpu" else name


def resolve_precision(precision: str | int | None, device: str) -> tuple[str, str]:
    """The Lightning precision for ``precision`` on ``device`` and a note saying why (``""`` when as asked).

    ``None`` is Lightning's default ``32-true``; ``auto`` is resolved as the module docstring says.
    """
    if precision is None:
        return "32-true", ""
    text = str(precision)
    if text != AUTO:
        return text, ""
    if device == "cuda":
        if not torch.cuda.is_available() or torch.cuda.is_bf16_supported():
            return "bf16-mixed", "auto: a GPU with bf16"
        return "16-mixed", "auto: this GPU has no bf16"
    if device == "cpu":
        if not cpu_has_native_bf16():
            return "32-true", "auto: this CPU has no native bf16 (AVX512-BF16 / AMX)"
        return "bf16-mixed", "auto: this CPU has native bf16 (AVX512-BF16 / AMX)"
    return "32-true", f"auto: fp32 on {device}"


_warned: set[str] = set()


def warn_if_bf16_is_slow(precision: str, device: str, where: str) -> Bf16Cost | None:
    """On a CPU, measure bf16 for a bf16 ``precision`` and log once per process if it is slower.

    ``where`` names what runs (``"fit"``, ``"predict"``); returns the measurement (None: not measured).
    """
    if device != "cpu" or str(precision) not in _BF16:
        return None
    cost = cpu_bf16_cost()
    if cost.slowdown > _SLOWER and where not in _warned:
        _warned.add(where)
        logger.warning(
            "%s: trainer.precision=%s on this CPU is slow: %s; set trainer.precision=32-true (or auto)",
            where,
            precision,
            cost.describe(),
        )
    return cost


def run_precision(trainer: Any, where: str = "fit") -> tuple[str, str]:
    """The precision ``lightning.Trainer`` gets for a recipe's ``trainer`` section here, and why.

    ``auto`` is resolved for ``trainer.accelerator``; a bf16 precision on a CPU where bf16 measures
    slower than fp32 is logged once with the measured cost.
    """
    device = device_of_accelerator(trainer.accelerator)
    precision, note = resolve_precision(trainer.precision, device)
    warn_if_bf16_is_slow(precision, device, where)
    return precision, note


@contextlib.contextmanager
def inference_autocast(precision: str | int | None, device: torch.device) -> Iterator[str]:
    """Autocast of a recipe's precision for no-grad inference on ``device``; yields the precision used.

    ``bf16-*`` runs under bf16 autocast, ``16-*`` under float16 (CUDA only; fp32 on a CPU), anything
    else in fp32. ``auto`` is resolved first; a slow CPU bf16 is reported once.
    """
    resolved, _ = resolve_precision(precision, device.type)
    dtype = None
    if resolved in _BF16:
        dtype = torch.bfloat16
        warn_if_bf16_is_slow(resolved, device.type, "predict")
    elif resolved in ("16-mixed", "16-true", "16") and device.type == "cuda":
        dtype = torch.float16
    if dtype is None:
        yield "32-true"
        return
    with torch.autocast(device.type, dtype=dtype):
        yield resolved
