"""``scripts/make_demo_checkpoint.py``: training windows, with and without rotation jitter."""

from __future__ import annotations

import pytest
import torch

from repo_scripts import load_script


@pytest.fixture(scope="module")
def script():
    return load_script("scripts/make_demo_checkpoint.py")


def test_jittered_windows_have_the_demo_size_and_turned_cameras(script):
    margin = script.render_training_set(1, 8, seed=100, margin=True)
    assert tuple(margin[0].images.shape[-2:]) == (
        script.SIZE[0] + 2 * script.MARGIN[0],
        script.SIZE[1] + 2 * script.MARGIN[1],
    )
    plain = script.sample_batch(margin, 1, 4, torch.Generator().manual_seed(0), rotation_jitter=1e-9)
    turned = script.sample_batch(margin, 1, 4, torch.Generator().manual_seed(0), rotation_jitter=1.0)
    assert plain["images"].shape == turned["images"].shape == (1, 4, 3, *script.SIZE)
    # same windows, same translations up to the turn; the quaternions differ by up to the jitter
    quat_change = (turned["pose_enc"][..., 3:7] - plain["pose_enc"][..., 3:7]).abs().amax()
    assert 1e-3 < float(quat_change) < 0.1
    assert torch.isfinite(turned["depth"]).all() and (turned["depth"] > 0).any()


def test_plain_windows_keep_the_unmargined_path(script):
    data = script.render_training_set(1, 8, seed=100)
    assert tuple(data[0].images.shape[-2:]) == script.SIZE
    batch = script.sample_batch(data, 1, 3, torch.Generator().manual_seed(0))
    assert batch["images"].shape == (1, 3, 3, *script.SIZE)
    torch.testing.assert_close(batch["pose_enc"][0, 0, :7], torch.tensor([0.0, 0, 0, 0, 0, 0, 1]))
