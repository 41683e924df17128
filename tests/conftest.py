"""Suite-wide settings: one torch thread.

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
def load_script():
    """``load_script("benchmarks/x.py")``: a repository script imported as a module (not a package)."""
    import importlib.util

    root = Path(__file__).resolve().parents[1]

    def load(relative: str):
        path = root / relative
        spec = importlib.util.spec_from_file_location(path.stem.replace("-", "_"), path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load
