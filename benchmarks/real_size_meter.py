"""What ``benchmarks/real_size.py`` measures inside a phase: peak memory three ways and time per step.

* tensor bytes: the CPU allocator's events (``torch.profiler`` with ``profile_memory``) give the
  high-water mark above the start; :func:`tracked_bytes` adds what was alive at the start
  (parameters, gradients, optimizer moments, counted by storage), so the sum is the step's peak of
  tensor memory, the quantity the memory plan predicts;
* process RSS: ``VmHWM`` after ``/proc/self/clear_refs`` was reset at the start of the span (file
  pages of a memory-mapped checkpoint count in it), and the peak of ``RssAnon`` sampled every 20 ms
  (memory the kernel cannot drop);
* seconds of each training step (profiler overhead included; it is small next to VGGT-1B's ops).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from contextlib import contextmanager
from typing import Any

import torch
from lightning.pytorch.callbacks import Callback


def proc_status(field: str) -> int:
    """Bytes of a ``/proc/self/status`` field (``VmRSS``, ``VmHWM``, ``RssAnon``, ``RssFile``)."""
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith(field + ":"):
                return 1024 * int(line.split()[1])
    raise KeyError(field)


def reset_peak_rss() -> None:
    """Reset ``VmHWM`` to the current RSS (Linux >= 4.0)."""
    with open("/proc/self/clear_refs", "w") as handle:
        handle.write("5")


class RssGuard:
    """Ends the process (exit status 3, one line on stderr) once its anonymous RSS passes ``limit``
    bytes: the machine is shared, and a phase over its budget must not push others out of memory."""

    def __init__(self, limit: int, interval: float = 0.05) -> None:
        self.limit = limit
        self.interval = interval

    def start(self) -> None:
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        while True:
            anon = proc_status("RssAnon")
            if anon > self.limit:
                limit = self.limit / 1e9
                sys.stderr.write(f"RSS guard: anonymous RSS {anon / 1e9:.2f} GB > {limit:.2f} GB\n")
                sys.stderr.flush()
                os._exit(3)
            time.sleep(self.interval)


class AnonSampler:
    """Peak ``RssAnon`` over a span, sampled by a daemon thread."""

    def __init__(self, interval: float = 0.02) -> None:
        self.interval = interval
        self.peak = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self.peak = proc_status("RssAnon")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self.peak = max(self.peak, proc_status("RssAnon"))

    def stop(self) -> int:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.peak = max(self.peak, proc_status("RssAnon"))
        return self.peak


def _storage_bytes(tensors: Any, seen: set[int]) -> int:
    total = 0
    for tensor in tensors:
        if isinstance(tensor, torch.Tensor) and tensor.device.type == "cpu":
            storage = tensor.untyped_storage()
            if storage.data_ptr() not in seen:
                seen.add(storage.data_ptr())
                total += storage.nbytes()
    return total


def tracked_bytes(module: torch.nn.Module, optimizers: list[torch.optim.Optimizer] = ()) -> int:
    """Bytes of the module's parameters, buffers and gradients and of the optimizers' state, by storage."""
    seen: set[int] = set()
    total = _storage_bytes(module.parameters(), seen) + _storage_bytes(module.buffers(), seen)
    total += _storage_bytes((p.grad for p in module.parameters()), seen)
    for optimizer in optimizers:
        for state in optimizer.state.values():
            total += _storage_bytes(state.values(), seen)
    return total


class Span:
    """One measured span: ``with span.measure(): ...`` then ``span.record``."""

    def __init__(self) -> None:
        self.record: dict[str, Any] = {}

    @contextmanager
    def measure(self, baseline: int = 0, profile: bool = True):
        from torch.profiler import ProfilerActivity
        from torch.profiler import profile as torch_profile

        sampler = AnonSampler()
        reset_peak_rss()
        rss_start = proc_status("VmRSS")
        sampler.start()
        start = time.perf_counter()
        prof = torch_profile(activities=[ProfilerActivity.CPU], profile_memory=True) if profile else None
        if prof is not None:
            prof.__enter__()
        try:
            yield self
        finally:
            if prof is not None:
                prof.__exit__(None, None, None)
            seconds = time.perf_counter() - start
            self.record = {
                "seconds": seconds,
                "rss_start": rss_start,
                "rss_peak": proc_status("VmHWM"),
                "anon_peak": sampler.stop(),
                "tracked_start": baseline,
            }
            if prof is not None:
                marks = allocator_increment(prof)
                self.record["tensor_increment"] = marks["peak"]
                self.record["tensor_peak"] = baseline + marks["peak"]
                for phase in MARKERS:
                    if phase in marks:
                        self.record[f"tensor_peak_{phase}"] = baseline + marks[phase]


MARKERS = {"network": 777_761, "forward": 777_773, "backward": 777_787}
"""Byte sizes of throw-away allocations that mark, in the profiler's event stream, the end of the
network's forward (the loss follows), of the whole forward and of the backward (sizes nothing
else allocates)."""


def mark(phase: str) -> None:
    """Leave a marker event in the allocator stream (allocated and freed at once)."""
    marker = torch.empty(MARKERS[phase], dtype=torch.uint8)
    del marker


def allocator_increment(prof: Any) -> dict[str, int]:
    """High-water marks of a finished profiler's allocator events above its start: over the whole span
    (``peak``) and up to each marker that occurred (``network``, ``forward``, ``backward``)."""
    events = [e for e in prof.profiler.kineto_results.events() if e.name() == "[memory]"]
    alive = peak = 0
    out: dict[str, int] = {}
    by_size = {size: phase for phase, size in MARKERS.items()}
    for event in sorted(events, key=lambda e: e.start_ns()):
        nbytes = event.nbytes()
        if nbytes in by_size and by_size[nbytes] not in out:
            out[by_size[nbytes]] = peak
        alive += nbytes
        peak = max(peak, alive)
    out["peak"] = peak
    return out


class StepMeter(Callback):
    """Per training step: the :class:`Span` record, the loss; fingerprints of every parameter at the
    start of training (sum in float64 and the first 16 values) to tell changed from unchanged ones."""

    def __init__(self, profile: bool = True) -> None:
        self.profile = profile
        self.steps: list[dict[str, Any]] = []
        self.start_fingerprints: dict[str, tuple[float, torch.Tensor]] = {}
        self.trainable: list[str] = []
        self._span: Span | None = None
        self._context: Any = None

    def on_train_start(self, trainer: Any, pl_module: Any) -> None:
        self.start_fingerprints = {n: fingerprint(p) for n, p in pl_module.model.named_parameters()}
        self.trainable = [n for n, p in pl_module.model.named_parameters() if p.requires_grad]
        pl_module.model.register_forward_hook(lambda *_: mark("network"))  # the loss comes next

    def on_train_batch_start(self, trainer: Any, pl_module: Any, batch: Any, batch_idx: int) -> None:
        baseline = tracked_bytes(pl_module, trainer.optimizers)
        self._span = Span()
        self._context = self._span.measure(baseline, self.profile)
        self._context.__enter__()

    def on_before_backward(self, trainer: Any, pl_module: Any, loss: Any) -> None:
        mark("forward")

    def on_after_backward(self, trainer: Any, pl_module: Any) -> None:
        mark("backward")

    def on_train_batch_end(
        self, trainer: Any, pl_module: Any, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        self._context.__exit__(None, None, None)
        loss = outputs["loss"] if isinstance(outputs, dict) else outputs
        record = dict(self._span.record)
        record["step"] = int(trainer.global_step)
        record["loss"] = float(loss) if loss is not None else float("nan")
        record["end_time"] = time.time()
        self.steps.append(record)


def fingerprint(tensor: torch.Tensor) -> tuple[float, torch.Tensor]:
    """``(sum in float64, first 16 values)`` of a tensor: enough to tell a changed tensor (an AdamW
    step moves every element) from an untouched one without keeping a copy."""
    flat = tensor.detach().reshape(-1)
    return float(flat.double().sum()), flat[:16].clone()


def same_fingerprint(a: tuple[float, torch.Tensor], b: tuple[float, torch.Tensor]) -> bool:
    return a[0] == b[0] and torch.equal(a[1], b[1])
