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


def test_frame0_point_maps_land_on_frame0_depth(script):
    """A pixel of frame i placed in frame 0's camera by the point target projects onto frame 0 at
    the depth frame 0 sees there (static scene, exact GT): the dense cross-frame target is right."""
    from gpa_adapt.geometry import project

    seq = script.render_training_set(1, 6, seed=100)[0]
    target = script.window_targets(seq.images[:4], seq.depth[:4], seq.gt_poses[:4], seq.K, True)
    scale = seq.depth[:4][seq.depth[:4] > 0].double().mean()
    points = target["points"][3].double()
    valid = target["point_valid"][3] & ~seq.dynamic_mask[3].bool()
    uv, z = project(points[valid], seq.K.double())
    height, width = script.SIZE
    inside = (uv[:, 0] > 0) & (uv[:, 0] < width - 1) & (uv[:, 1] > 0) & (uv[:, 1] < height - 1) & (z > 0)
    u, v = uv[inside, 0].round().long(), uv[inside, 1].round().long()
    frame0 = seq.depth[0].double()[v, u] / scale
    seen = frame0 > 0
    relative = ((z[inside][seen] - frame0[seen]).abs() / frame0[seen]).median()
    assert inside.float().mean() > 0.5
    assert float(relative) < 0.03  # nearest-pixel lookup; occlusions are the minority
    # frame 0's own points are its back-projected (normalised) depth
    own = target["points"][0][target["point_valid"][0]]
    torch.testing.assert_close(own[:, 2], target["depth"][0][target["point_valid"][0]])


def test_path_loss_divides_by_the_windows_step(script):
    data = script.render_training_set(1, 12, seed=100)
    batch = script.sample_batch(data, 2, 4, torch.Generator().manual_seed(1))
    steps = script.path_lengths(batch["pose_enc"])
    centres = script.encoding_poses(batch["pose_enc"])[..., :3, 3]
    direct = (centres[:, 1:] - centres[:, :-1]).norm(dim=-1).mean(1)
    torch.testing.assert_close(steps, direct.clamp_min(script.MIN_STEP))
    assert bool((steps >= script.MIN_STEP).all())


def test_point_head_trains_and_is_dropped_from_the_packaged_file(script, tmp_path):
    settings = script.Settings(point_weight=1.0)
    assert "point" in script.stand_in_config(settings).heads
    model = script.build_vggt(script.stand_in_config(settings))
    path = tmp_path / "stand-in.safetensors"
    script.write_checkpoint(model, path)
    from gpa_adapt.backbone import load_backbone

    loaded = load_backbone(path)
    assert loaded.point_head is None and loaded.camera_head is not None and loaded.depth_head is not None
    torch.testing.assert_close(
        loaded.aggregator.state_dict()["camera_token"], model.aggregator.state_dict()["camera_token"]
    )


def test_resumed_pre_training_equals_the_uninterrupted_run(script, tmp_path, monkeypatch):
    """Two steps, save, two more after --resume == four steps straight (same weights, bit for bit)."""
    monkeypatch.setattr(script, "CURVE_SEEDS", (9101,))
    tiny = {"steps": 4, "sequences": 1, "frames": 10, "batch": 1, "point_weight": 1.0, "path_weight": 1.0}
    settings = script.Settings(**tiny, max_window=3)
    straight, done = script.train(settings, tmp_path / "a", eval_every=100, curve_frames=10)
    assert done
    script.train(settings, tmp_path / "b", sitting_steps=2, eval_every=100, curve_frames=10)
    saved = torch.load(tmp_path / "b" / "state.pt", weights_only=True)
    assert saved["step"] == 2
    resumed, done = script.train(settings, tmp_path / "b", resume=True, eval_every=100, curve_frames=10)
    assert done
    for (name, a), (_, b) in zip(straight.state_dict().items(), resumed.state_dict().items()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
    assert (tmp_path / "a" / "curve.csv").read_text().startswith("step,t_l1,t_l1_constant,order_rho")


def test_bf16_autocast_smoke_step(script):
    """The GPU path's precision runs on the CPU too (one step, finite loss)."""
    settings = script.Settings(batch=1, precision="bf16", point_weight=1.0, path_weight=1.0)
    data = script.render_training_set(1, 8, seed=100)
    model = script.build_vggt(script.stand_in_config(settings))
    batch = script.sample_batch(data, 1, 3, torch.Generator().manual_seed(0), with_points=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        total, parts = script.pretrain_loss(model, batch, settings)
    total.backward()
    assert torch.isfinite(total) and set(parts) == {"camera", "path", "depth", "point"}


def test_patch_flow_tracks_patches_into_frame0(script):
    """Frame 0 does not move; a later frame's patches, read at their tracked place in frame 0, look
    like themselves far more than at the same place (a real displacement, in patch units)."""
    seq = script.render_training_set(2, 30, seed=100)[1]  # a drive without a stop
    patch, idx = 14, torch.arange(20, 28, 2)
    target = script.window_targets(seq.images[idx], seq.depth[idx], seq.gt_poses[idx], seq.K, True, patch)
    flow, valid = target["flow"], target["flow_valid"]
    assert flow.shape == (4, script.SIZE[0] // patch, script.SIZE[1] // patch, 2)
    assert float(flow[0].abs().max()) < 1e-9 and float(valid[0].float().mean()) > 0.5  # sky is invalid
    height, width = script.SIZE
    rows, cols = torch.meshgrid(torch.arange(height // patch), torch.arange(width // patch), indexing="ij")
    centre = torch.stack([cols, rows], -1).float() * patch + (patch - 1) / 2
    tracked = centre + flow[3] * patch

    def to_grid(uv):
        return torch.stack([(uv[..., 0] + 0.5) / width * 2 - 1, (uv[..., 1] + 0.5) / height * 2 - 1], -1)

    grid, same = to_grid(tracked), to_grid(centre)
    frame3 = torch.nn.functional.avg_pool2d(seq.images[idx[3]][None], patch)[0]
    blurred0 = torch.nn.functional.avg_pool2d(seq.images[idx[0]][None], patch, stride=1, padding=patch // 2)
    blurred0 = blurred0[..., :height, :width]

    def error(at):
        sampled = torch.nn.functional.grid_sample(blurred0, at[None], align_corners=False)[0]
        return float((sampled - frame3).abs().mean(0)[valid[3]].mean())

    assert float(flow[3].norm(dim=-1)[valid[3]].mean()) > 0.2  # it moved
    assert error(grid) < 0.6 * error(same)


def test_gpu_profile_fits_the_packaged_budget_and_flags_still_win(script):
    args = script.parse_args(["--profile", "gpu", "--batch", "8"])
    assert args.device == "cuda" and args.precision == "bf16" and args.batch == 8 and args.width == 128
    fields = {f.name for f in script.dataclasses.fields(script.Settings)}
    settings = script.Settings(**{k: v for k, v in vars(args).items() if k in fields})
    config = script.stand_in_config(settings).with_heads(["camera", "depth"])
    parameters = sum(p.numel() for p in script.build_vggt(config).parameters())
    assert parameters * 4 <= script.MAX_PACKAGED_BYTES  # float32 within the 25 MB budget
    assert parameters > 4 * 756_604  # and several times the old stand-in


@pytest.mark.slow
def test_gpu_pretrain_script_smoke_path(tmp_path):
    """benchmarks/gpu_pretrain.sh end to end on the CPU at toy size (SMOKE=1)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "SMOKE": "1", "OUT": str(tmp_path), "PYTHON": sys.executable}
    done = subprocess.run(["bash", str(root / "benchmarks" / "gpu_pretrain.sh")], env=env, timeout=1800)
    assert done.returncode == 0
    assert (tmp_path / "pretrain" / "stand-in.safetensors").is_file()
    assert "constant velocity" in (tmp_path / "pretrain" / "suite.log").read_text()


def test_resume_with_steps_retargets_the_schedule(script, tmp_path, monkeypatch):
    """--resume --steps N: the saved run ends at N (not at its old length); N <= step is refused."""
    monkeypatch.setattr(script, "CURVE_SEEDS", (9101,))
    tiny = {"steps": 10, "sequences": 1, "frames": 10, "batch": 1}
    settings = script.Settings(**tiny, max_window=3)
    script.train(settings, tmp_path, sitting_steps=2, eval_every=100, curve_frames=10)
    with pytest.raises(ValueError, match="already at step 2"):
        script.train(settings, tmp_path, resume=True, schedule_steps=2, eval_every=100, curve_frames=10)
    _, done = script.train(settings, tmp_path, resume=True, schedule_steps=3, eval_every=100, curve_frames=10)
    saved = torch.load(tmp_path / "state.pt", weights_only=True)
    assert done and saved["step"] == 3 and saved["settings"]["steps"] == 3
    args = script.parse_args(["--state", str(tmp_path), "--resume"])
    assert args.schedule_steps is None and args.steps == script.Settings().steps
    assert script.parse_args(["--state", str(tmp_path), "--resume", "--steps", "7"]).schedule_steps == 7
    threads = ["--threads", str(torch.get_num_threads())]
    with pytest.raises(SystemExit, match="already at step 3"):
        script.main(["--state", str(tmp_path), "--resume", "--steps", "3", *threads])
    empty = tmp_path / "empty"
    with pytest.raises(SystemExit, match=f"--resume: no saved state at {empty / 'state.pt'}"):
        script.main(["--state", str(empty), "--resume", *threads])
    assert not empty.exists()  # nothing written for a run that cannot resume


def test_resume_with_sequences_renders_more_streets(script, tmp_path, monkeypatch, capsys):
    """--resume --sequences N: the saved run continues on N training streets, the first ones the same."""
    monkeypatch.setattr(script, "CURVE_SEEDS", (9101,))
    rendered = []
    render = script.render_training_set

    def counted(count, *args, **kwargs):
        rendered.append(count)
        return render(count, *args, **kwargs)

    monkeypatch.setattr(script, "render_training_set", counted)
    settings = script.Settings(steps=10, sequences=1, frames=10, batch=1, max_window=3)
    quick = {"sitting_steps": 1, "eval_every": 100, "curve_frames": 10}
    script.train(settings, tmp_path, **quick)
    script.train(settings, tmp_path, resume=True, sequences=2, **quick)
    saved = torch.load(tmp_path / "state.pt", weights_only=True)
    assert rendered == [1, 2] and saved["step"] == 2 and saved["settings"]["sequences"] == 2
    args = script.parse_args(["--state", str(tmp_path), "--resume"])
    assert args.resume_sequences is None and args.sequences == script.Settings().sequences
    assert script.parse_args(["--state", str(tmp_path), "--resume", "--sequences", "5"]).resume_sequences == 5
    with pytest.raises(SystemExit):
        script.parse_args(["--sequences", "0"])
    assert "--sequences 0: expected at least 1 training street" in capsys.readouterr().err


def test_colour_jitter_changes_a_window_once_and_leaves_its_targets(script):
    """--color-jitter: one brightness / contrast / tint change shared by a window's frames (so they
    stay photometrically consistent), within COLOR_JITTER's ranges; geometry targets unchanged, and
    a run without it draws exactly the windows it drew before the option existed."""
    flat = torch.full((3, 3, 4, 5), 0.5)  # three identical frames
    out = script.jitter_colors(flat, torch.Generator().manual_seed(3))
    torch.testing.assert_close(out[0], out[1])
    torch.testing.assert_close(out[0], out[2])
    low = 0.5 * script.COLOR_JITTER["brightness"][0] * script.COLOR_JITTER["gain"][0]
    high = 0.5 * script.COLOR_JITTER["brightness"][1] * script.COLOR_JITTER["gain"][1]
    assert bool(((out >= low) & (out <= high)).all())
    assert float((out - 0.5).abs().amax()) > 1e-3  # it did change the window
    ramp = torch.linspace(0, 1, 60).view(1, 1, 3, 20).expand(2, 3, 3, 20)
    jittered = script.jitter_colors(ramp, torch.Generator().manual_seed(4))
    assert bool(((jittered >= 0) & (jittered <= 1)).all())
    torch.testing.assert_close(jittered[0], jittered[1])

    data = script.render_training_set(1, 8, seed=100)
    before = script.sample_batch(data, 2, 3, torch.Generator().manual_seed(0))
    off = script.sample_batch(data, 2, 3, torch.Generator().manual_seed(0), color_jitter=0.0)
    on = script.sample_batch(data, 2, 3, torch.Generator().manual_seed(0), color_jitter=1.0)
    for key in before:
        torch.testing.assert_close(off[key], before[key])
    assert float((on["images"] - before["images"]).abs().amax()) > 1e-3
    torch.testing.assert_close(on["pose_enc"][0], before["pose_enc"][0])  # first window: same draw
    torch.testing.assert_close(on["depth"][0], before["depth"][0])


def test_colour_jitter_flag_is_checked_and_resumable(script, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(script, "CURVE_SEEDS", (9101,))
    settings = script.Settings(steps=10, sequences=1, frames=10, batch=1, max_window=3)
    quick = {"sitting_steps": 1, "eval_every": 100, "curve_frames": 10}
    script.train(settings, tmp_path, **quick)
    script.train(settings, tmp_path, resume=True, color_jitter=0.5, **quick)
    saved = torch.load(tmp_path / "state.pt", weights_only=True)
    assert saved["step"] == 2 and saved["settings"]["color_jitter"] == 0.5
    assert "colour-jittered windows: 0.0 -> 0.5" in capsys.readouterr().out
    assert script.parse_args([]).color_jitter == 0.0
    assert script.parse_args(["--color-jitter", "0.5"]).color_jitter == 0.5
    args = script.parse_args(["--state", str(tmp_path), "--resume"])
    assert args.resume_color_jitter is None
    assert (
        script.parse_args(["--state", str(tmp_path), "--resume", "--color-jitter", "0.3"]).resume_color_jitter
        == 0.3
    )
    with pytest.raises(SystemExit):
        script.parse_args(["--color-jitter", "1.5"])
    assert "--color-jitter 1.5: expected a fraction between 0 and 1" in capsys.readouterr().err
