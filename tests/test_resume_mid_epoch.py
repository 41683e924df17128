"""A run stopped by SIGTERM in the middle of an epoch and resumed ends with the same weights as one that
never stopped (same windows, optimizer moments, schedule and random state), and a step's gradients
are freed as soon as the optimizer has used them."""

from __future__ import annotations

import os
import signal

import pytest
import torch
from lightning.pytorch.callbacks import Callback
from safetensors.torch import load_file

from gpa_adapt.adapt import fit
from gpa_adapt.errors import Interrupted

# 3 of an epoch's 50 windows, then 3 more; warm-up and a cosine over the 6 steps both in play
OVERRIDES = {
    "trainer": {"max_steps": 6, "enable_progress_bar": False},
    "data": {"windows_per_epoch": 50},
    "optim": {"warmup_steps": 2},
    "eval": {"sequences": []},
}


class _SigtermAt(Callback):
    """SIGTERM to this process at the end of training step ``step`` (as a scheduler would send it)."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step == self.step:
            os.kill(os.getpid(), signal.SIGTERM)


class _GradientsAtStepStart(Callback):
    """Records whether any gradient is alive when a training step begins."""

    def __init__(self) -> None:
        self.alive: list[bool] = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.alive.append(any(p.grad is not None for p in pl_module.parameters()))


def _recipe() -> dict:
    return {"defaults": ["tiny"], **OVERRIDES}


@pytest.mark.filterwarnings("error:You're resuming from a checkpoint that ended before the epoch ended")
def test_sigterm_mid_epoch_then_resume_equals_the_uninterrupted_run(tmp_path):
    grads = _GradientsAtStepStart()
    straight = fit(_recipe(), tmp_path / "straight", say=lambda _: None, callbacks=[grads])
    assert grads.alive == [False] * 6  # the previous step's gradients never live through a forward

    stopped = tmp_path / "stopped"
    with pytest.raises(Interrupted) as err:
        fit(_recipe(), stopped, say=lambda _: None, callbacks=[_SigtermAt(3)])
    assert err.value.step == 3
    resumed = fit(_recipe(), stopped, resume=True, say=lambda _: None)
    assert straight["global_step"] == resumed["global_step"] == 6
    a, b = load_file(straight["checkpoint"]), load_file(resumed["checkpoint"])
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])][:5]
