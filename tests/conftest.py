"""Suite-wide settings: one torch thread.

Most tensors in the suite are small, so threads buy little and oversubscribe the two CI cores when a
test starts subprocesses (DDP, benchmarks); one thread also keeps reductions deterministic.
"""

from __future__ import annotations

import torch

torch.set_num_threads(1)
