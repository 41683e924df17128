"""Suite-wide settings (one torch thread) and the one tiny trained run that read-only tests share.

Most tensors in the suite are small, so threads buy little and oversubscribe the two CI cores when a
test starts subprocesses (DDP, benchmarks); one thread also keeps reductions deterministic.
"""

from __future__ import annotations

from pathlib import Path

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


@pytest.fixture(scope="session")
def exported(tmp_path_factory) -> Path:
    """A finished 2-step ``fit --recipe tiny`` run folder (``adapted.safetensors``,
    ``checkpoints/last.ckpt``); tests only read it."""
    from gpa_adapt.cli import main

    out = tmp_path_factory.mktemp("tiny-fit") / "run"
    assert main(["fit", "--recipe", "tiny", "--out", str(out), "trainer.max_steps=2"]) == 0
    return out
