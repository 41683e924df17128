"""Torch intra-op threads for code made of many small tensor ops."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch

__all__ = ["single_threaded"]


@contextmanager
def single_threaded() -> Iterator[None]:
    """Run torch ops on one intra-op thread, restoring the caller's setting after: for many small ops
    (rendering, the pose graph's per-window and per-loop tensors) thread hand-offs cost more than they
    save, by orders of magnitude on a busy 2-core machine."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)
