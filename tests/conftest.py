"""Suite-wide settings: one torch thread.

Most tensors in the suite are small, so threads buy little and oversubscribe the two CI cores when a
test starts subprocesses (DDP, benchmarks); one thread also keeps reductions deterministic.
"""

from __future__ import annotations

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture
def single_thread():
    """One torch thread for this test, restored afterwards (reference vectors, measured CPU peaks)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
