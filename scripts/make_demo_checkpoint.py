"""Build ``assets/demo-clear.safetensors``: a tiny VGGT pre-trained *supervised* on clear streets.

This is the toy stand-in for VGGT's supervised pre-training: the tiny network (``VGGTConfig.preset("tiny")``
with camera and depth heads only) learns VGGT's outputs — the 9-number pose encoding and exp-activated
depth with an ``expp1`` confidence, in VGGT's normalised scale — from the exact ground truth of
``clear`` synthetic sequences. ``recipes/demo.yaml`` then adapts it, self-supervised, to another preset.

Training data covers the motion a driving camera sees: every route of the renderer but the loop
(gentle curves both ways, 90-degree junction turns, hills with pitch and roll from bumps), speed
changes and stops, several focal lengths and principal points; windows of 3 to 6 frames with frame
steps 1 to 3. Losses follow VGGT's recipe in spirit: L1 on every camera-head iteration (later
iterations weigh more) with the quaternion slots weighted up (``--rotation-weight``: a degree of
rotation moves a quaternion slot by only 0.009, so unweighted L1 is all translation and field of
view), and the confidence-weighted depth error ``C·|d - d*| - alpha·log C``. Ground truth of a window
is expressed in frame 0's camera and divided by the window's mean valid depth (VGGT normalises by the
mean distance of the points to the first camera).

At the end the script scores the network (VGGT reading) and the constant-velocity baseline on
held-out ``clear`` sequences of turning routes (seeds never used for training) and prints both.

``--rotation-jitter P`` (default 0, off) renders the training streets with a margin and shows a
fraction ``P`` of the windows through cameras turned by up to ±6 deg of yaw and ±1.5 deg of pitch and
roll per frame (:func:`gpa_adapt.synth.rotated_views.rotated_views`: exact images, depth and poses),
so that rotation cannot be guessed from the road's appearance; ``--translation-weight`` scales the
translation slots of the camera loss. In 12-minute probes (about 1,500 steps, 1 thread) they did
not help: ``--rotation-jitter 0.5 --translation-weight 10`` left in-window translation at ~30x the
constant-velocity error, as without, and rotation was worse (``benchmarks/RESULTS.md``).

The packaged file came from ``--minutes 70 --threads 1`` on the shared 2-core sandbox (10,931 steps
of 4 windows; 83 s of rendering first): held-out ATE 2.189 m against 1.917 m for constant velocity,
so the target of half the constant-velocity error is *not* met (the previous file: 2.034 m). A
wall-clock budget depends on the machine; ``--steps N`` fixes the schedule instead (the same seed
and steps give the same weights on the same torch build and thread count).

Usage::

    python scripts/make_demo_checkpoint.py [--minutes 70 | --steps 11000] [--threads 2] [--out PATH]
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import torch

from gpa_adapt.backbone import VGGTConfig, build_vggt, extri_intri_to_pose_encoding
from gpa_adapt.backbone.loading import save_backbone
from gpa_adapt.geometry import se3_inverse, so3_exp
from gpa_adapt.synth import render_sequence, rotated_views

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "src" / "gpa_adapt" / "assets" / "demo-clear.safetensors"
SIZE = (56, 168)
ROUTES = ("curves", "junctions", "hills", "mixed")
HELD_OUT = (
    "synth:clear?route=junctions&frames=60&seed={seed}&size=56x168&stops=0",
    "synth:clear?route=curves&frames=60&seed={seed}&size=56x168&stops=0",
)
HELD_OUT_SEEDS = (9001, 9002)  # training renders use seeds 100 + i, far from these
MARGIN = (
    8,
    24,
)  # rows, columns rendered around SIZE for rotation jitter (same 1:3 aspect, so one focal scale)
JITTER_DEG = (1.5, 6.0, 1.5)  # largest pitch (x), yaw (y), roll (z) turn of a jittered frame


def demo_config() -> VGGTConfig:
    """The demo network: the tiny preset with only the camera and depth heads."""
    return VGGTConfig.preset("tiny").with_heads(["camera", "depth"])


def render_training_set(count: int, frames: int, seed: int, margin: bool = False) -> list:
    """``count`` clear sequences of ``frames`` frames at :data:`SIZE` (plus :data:`MARGIN` on each
    side when ``margin``, with the focal length of the unmargined frame), cycling through the routes
    with random focal scale, principal point, stops and speed changes."""
    size = (SIZE[0] + 2 * MARGIN[0], SIZE[1] + 2 * MARGIN[1]) if margin else SIZE
    sequences = []
    for i in range(count):
        g = torch.Generator().manual_seed(seed + i)
        u = torch.rand(4, generator=g).tolist()
        sequences.append(
            render_sequence(
                "clear",
                frames,
                size=size,
                seed=seed + i,
                route=ROUTES[i % len(ROUTES)],
                stops=int(i % 3 == 0),
                focal_scale=(0.8 + 0.5 * u[0]) * (SIZE[1] / size[1] if margin else 1.0),
                principal_dx=0.06 * (u[1] - 0.5),
                principal_dy=0.06 * (u[2] - 0.5),
                speed_change=0.5 * u[3],
            )
        )
    return sequences


def _jitter_rotations(frames: int, generator: torch.Generator) -> torch.Tensor:
    """``(frames, 3, 3)`` independent turns, uniform within :data:`JITTER_DEG` per axis."""
    limit = torch.deg2rad(torch.tensor(JITTER_DEG, dtype=torch.float64))
    return so3_exp((2 * torch.rand(frames, 3, generator=generator, dtype=torch.float64) - 1) * limit)


def sample_batch(
    sequences: list,
    batch: int,
    window: int,
    generator: torch.Generator,
    max_step: int = 3,
    rotation_jitter: float = 0.0,
) -> dict[str, torch.Tensor]:
    """Random windows (frame step 1 to ``max_step``) with VGGT-normalised ground truth.

    With ``rotation_jitter > 0`` the sequences must carry :data:`MARGIN`; that fraction of the
    windows is seen through turned cameras, the rest through the plain centre crop.

    Returns ``images (B, S, 3, H, W)``, ``pose_enc (B, S, 9)``, ``depth (B, S, H, W)`` (0 = invalid).
    """
    images, encodings, depths = [], [], []
    for _ in range(batch):
        seq = sequences[int(torch.randint(len(sequences), (1,), generator=generator))]
        step = int(torch.randint(1, max_step + 1, (1,), generator=generator))
        start = int(torch.randint(len(seq.images) - (window - 1) * step, (1,), generator=generator))
        idx = torch.arange(start, start + window * step, step)
        frames, depth, poses, K = seq.images[idx].float(), seq.depth[idx].double(), seq.gt_poses[idx], seq.K
        if rotation_jitter > 0:
            turned = float(torch.rand(1, generator=generator)) < rotation_jitter
            turns = _jitter_rotations(window, generator) if turned else torch.eye(3).expand(window, 3, 3)
            frames, depth, poses, K = rotated_views(frames, depth.float(), poses, K, turns, SIZE)
            depth = depth.double()
        poses = se3_inverse(poses[:1].double()) @ poses.double()
        valid = depth > 0
        scale = depth[valid].mean()
        poses[:, :3, 3] /= scale
        w2c = se3_inverse(poses)
        encodings.append(extri_intri_to_pose_encoding(w2c, K.double().expand(window, 3, 3), SIZE).float())
        depths.append((depth / scale).float())
        images.append(frames)
    return {"images": torch.stack(images), "pose_enc": torch.stack(encodings), "depth": torch.stack(depths)}


def supervised_loss(
    model: torch.nn.Module,
    batch: dict[str, torch.Tensor],
    rotation_weight: float = 10.0,
    alpha: float = 0.2,
    translation_weight: float = 1.0,
) -> tuple:
    """VGGT-style camera + confidence-weighted depth loss; returns ``(total, camera, depth)``."""
    out = model(batch["images"])
    target = batch["pose_enc"]
    slot_weight = torch.ones(target.shape[-1])
    slot_weight[0:3] = translation_weight
    slot_weight[3:7] = rotation_weight
    iterations = out["pose_enc_list"]
    weights = [0.6 ** (len(iterations) - 1 - i) for i in range(len(iterations))]
    camera = sum(w * ((p - target).abs() * slot_weight).mean() for w, p in zip(weights, iterations))
    camera = camera / sum(weights)
    depth, conf = out["depth"][..., 0], out["depth_conf"]
    valid = batch["depth"] > 0
    err = (depth - batch["depth"]).abs()
    depth_loss = (conf * err - alpha * torch.log(conf))[valid].mean()
    return 5.0 * camera + depth_loss, camera.detach(), depth_loss.detach()


def train(
    minutes: float | None,
    seed: int,
    sequences: int,
    frames: int,
    batch: int = 4,
    lr: float = 5e-4,
    rotation_weight: float = 10.0,
    log_every: int = 100,
    steps: int | None = None,
    rotation_jitter: float = 0.0,
    translation_weight: float = 1.0,
) -> torch.nn.Module:
    """Pre-train the demo network for ``steps`` steps or else a wall-clock budget of ``minutes``
    (cosine LR over either); returns it in eval mode."""
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    t0 = time.time()
    data = render_training_set(sequences, frames, seed=100 + seed, margin=rotation_jitter > 0)
    print(f"rendered {sequences} x {frames} frames in {time.time() - t0:.0f} s", flush=True)
    model = build_vggt(demo_config())
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.01)
    budget = (minutes or 0.0) * 60.0
    start = time.time()
    step = 0
    while (step < steps) if steps else (time.time() - start < budget):
        progress = step / steps if steps else (time.time() - start) / budget
        factor = min(1.0, (step + 1) / 200) * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * progress)))
        for group in optimizer.param_groups:
            group["lr"] = lr * factor
        window = int(torch.randint(3, 7, (1,), generator=generator))
        windows = sample_batch(data, batch, window, generator, rotation_jitter=rotation_jitter)
        total, camera, depth = supervised_loss(
            model, windows, rotation_weight, translation_weight=translation_weight
        )
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        if step % log_every == 0:
            elapsed = time.time() - start
            print(
                f"step {step:6d}  {elapsed:6.0f} s  lr {lr * factor:.2e}  "
                f"camera {camera:.4f}  depth {depth:.4f}",
                flush=True,
            )
        step += 1
    print(f"{step} steps in {time.time() - start:.0f} s", flush=True)
    return model.eval()


def score_held_out(model: torch.nn.Module) -> dict[str, float]:
    """ATE RMSE (m, Sim(3)) of the network (VGGT reading, the demo's eval windows) and of constant
    velocity, pooled over the held-out turning sequences."""
    from gpa_adapt.adapt import GPAModule
    from gpa_adapt.adapt.evaluate import evaluate_baselines, evaluate_model
    from gpa_adapt.recipe import load_recipe

    specs = [spec.format(seed=s) for spec in HELD_OUT for s in HELD_OUT_SEEDS]
    recipe = load_recipe("bench", ["heads.mode=vggt", "eval.plot=false"])
    module = GPAModule(recipe, model=model)
    network = evaluate_model(module, specs, recipe.eval)
    baselines, _ = evaluate_baselines(specs, ["constant_velocity"], recipe.eval.align)
    return {"network": network["ate_rmse"], "constant_velocity": baselines["constant_velocity"]["ate_rmse"]}


def main(argv: list[str] | None = None) -> Path:
    """Command-line entry point; returns the written path."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=70.0, help="training wall-clock budget (default 70)")
    parser.add_argument("--steps", type=int, help="train exactly this many steps instead of --minutes")
    parser.add_argument("--sequences", type=int, default=24, help="clear sequences to render (default 24)")
    parser.add_argument("--frames", type=int, default=60, help="frames per sequence (default 60)")
    parser.add_argument("--batch", type=int, default=4, help="windows per step (default 4)")
    parser.add_argument("--lr", type=float, default=5e-4, help="peak learning rate (default 5e-4)")
    parser.add_argument(
        "--rotation-weight", type=float, default=10.0, help="quaternion slot weight (default 10)"
    )
    parser.add_argument(
        "--translation-weight", type=float, default=1.0, help="translation slot weight (default 1)"
    )
    parser.add_argument(
        "--rotation-jitter",
        type=float,
        default=0.0,
        help="fraction of windows seen through turned cameras (default 0: off)",
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output file (default {DEFAULT_OUT})")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    model = train(
        args.minutes,
        args.seed,
        args.sequences,
        args.frames,
        args.batch,
        args.lr,
        args.rotation_weight,
        steps=args.steps,
        rotation_jitter=args.rotation_jitter,
        translation_weight=args.translation_weight,
    )
    scores = score_held_out(model)
    print(
        f"held-out clear turning routes, ATE rmse: network {scores['network']:.3f} m, "
        f"constant velocity {scores['constant_velocity']:.3f} m "
        f"(ratio {scores['network'] / scores['constant_velocity']:.2f})",
        flush=True,
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    size = save_backbone(model, args.out)
    print(f"wrote {args.out} ({size / 1e6:.1f} MB)")
    return args.out


if __name__ == "__main__":
    main()
