"""Each half of the GPA objective on its own, with the packaged network (issue 20, item 2).

Before any recipe is tuned, each half of the self-supervised signal must be shown to teach the
network something by itself, on the demo target and on two targets the demo never uses:

(a) **depth**: the poses in the loss are the ground truth, so only the depth branch gets a
    gradient; the median-scaled AbsRel of the depth (Monodepth2 protocol) must fall;
(b) **poses**: the depth in the loss is the ground truth (no confidence), so only the camera
    branch gets a gradient; the per-window pose error must fall;
(c) **both**, as the recipes run (the network's own depth, confidence and poses).

Ground truth enters in the network's own units: every window's translations and depths are divided
by the window's mean valid ground-truth depth, the normalisation the stand-in was pre-trained in
(``scripts/make_demo_checkpoint.py``). The loop is the recipe's: its trainable set, AdamW groups,
warm-up and cosine schedule, gradient clipping, one random window of ``data.window`` frames per
step from the target sequence. Scores (GPA reading, data-set K) over every window of the target
(stride 3): per-window camera-centre error after a Sim(3) fit and rotation error relative to frame
0, each as a ratio to constant velocity (equal steps along z) and to no rotation; depth AbsRel over
all frames (:func:`gpa_adapt.metrics.depth_errors`, per-frame median scaling).

    python benchmarks/adaptation_parts.py                       # bench recipe, 3 targets, 3 parts
    python benchmarks/adaptation_parts.py --steps 300 --parts a b
    python benchmarks/adaptation_parts.py --recipe bench optim.lr=1e-4
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from gpa_adapt.adapt import GPAModule
from gpa_adapt.adapt.optim import build_optimizer
from gpa_adapt.geometry import rotation_angle, se3_inverse
from gpa_adapt.geometry.sim3 import umeyama
from gpa_adapt.losses import reverse_window_poses
from gpa_adapt.metrics import depth_errors
from gpa_adapt.synth import render_sequence

TARGETS = {
    "demo (snow/junctions/7)": ("snow", "junctions", 7),
    "urban/curves/41": ("urban", "curves", 41),
    "dusk/junctions/43": ("dusk", "junctions", 43),
}
PARTS = {"a": "depth learns (GT poses)", "b": "poses learn (GT depth)", "c": "both (as the recipe runs)"}
SIZE = (56, 168)
FRAMES = 60


@dataclass
class Target:
    """A rendered target: ``images (N, 3, H, W)``, ``depth (N, H, W)`` (0 = sky), ``poses (N, 4, 4)``,
    ``K (3, 3)``."""

    images: torch.Tensor
    depth: torch.Tensor
    poses: torch.Tensor
    K: torch.Tensor


def render(preset: str, route: str, seed: int) -> Target:
    seq = render_sequence(preset, FRAMES, size=SIZE, seed=seed, route=route, stops=0)
    return Target(seq.images.float(), seq.depth.float(), seq.gt_poses.double(), seq.K.float())


def window_truth(target: Target, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """GT poses relative to the window's first frame and GT depth, both divided by the window's
    mean valid depth: ``(S, 4, 4)`` float32, ``(S, H, W)`` float32 (0 = invalid)."""
    depth = target.depth[idx]
    scale = depth[depth > 0].mean()
    poses = se3_inverse(target.poses[idx[:1]]) @ target.poses[idx]
    poses[:, :3, 3] /= float(scale)
    return poses.float(), depth / scale


def part_loss(module: GPAModule, target: Target, idx: torch.Tensor, part: str):
    """The GPA objective on one window with the chosen half taken from ground truth."""
    images = target.images[idx][None]
    K = target.K[None]
    out = module(images, K)
    gt_poses, gt_depth = window_truth(target, idx)
    batch = {"images": images, "intrinsics": K, "pred_intrinsics": out.intrinsics}
    if part == "a":
        poses = gt_poses[None]
        batch.update(depth=out.depth, conf=out.conf, poses=poses, poses_reverse=poses)
    elif part == "b":
        batch.update(depth=gt_depth[None], conf=None, poses=out.poses)
    else:
        batch.update(depth=out.depth, conf=out.conf, poses=out.poses)
    requires = getattr(module.loss_fn, "requires", ())
    if "poses_reverse" in requires and "poses_reverse" not in batch:
        batch["poses_reverse"] = reverse_window_poses(module(images.flip(1), K).poses)
    return module.loss_fn(batch)


def adapt(module: GPAModule, target: Target, part: str, steps: int, seed: int) -> list[float]:
    """The recipe's optimisation loop on random windows of ``target``; returns the loss curve."""
    recipe = module.recipe
    window = int(recipe.data.window)
    built = build_optimizer(module.model, recipe.optim, steps, module.reinitialised)
    optimizer, scheduler = built["optimizer"], built["lr_scheduler"]["scheduler"]
    clip = recipe.trainer.gradient_clip_val
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    module.train()
    curve = []
    for _ in range(steps):
        start = int(torch.randint(len(target.images) - window + 1, (1,), generator=generator))
        result = part_loss(module, target, torch.arange(start, start + window), part)
        optimizer.zero_grad(set_to_none=True)
        result.total.backward()
        if clip:
            torch.nn.utils.clip_grad_norm_([p for p in module.model.parameters() if p.requires_grad], clip)
        optimizer.step()
        scheduler.step()
        curve.append(float(result.total.detach()))
    module.eval()
    return curve


def window_errors(poses: torch.Tensor, truth: torch.Tensor) -> tuple[float, float]:
    """``(S, 4, 4)`` vs truth (frame 0 = I) -> (Sim(3) camera-centre RMSE, mean rotation error deg)."""
    est, gt = poses[:, :3, 3].double(), truth[:, :3, 3].double()
    aligned = umeyama(est, gt).apply_points(est)
    centre = float(((aligned - gt) ** 2).sum(-1).mean().sqrt())
    rel = poses[1:, :3, :3].double().transpose(-1, -2) @ truth[1:, :3, :3].double()
    return centre, float(torch.rad2deg(rotation_angle(rel)).mean())


def constant_velocity(length: int) -> torch.Tensor:
    poses = torch.eye(4, dtype=torch.float64).repeat(length, 1, 1)
    poses[:, 2, 3] = torch.arange(length, dtype=torch.float64)
    return poses


@torch.no_grad()
def score(module: GPAModule, target: Target, window: int, stride: int = 3) -> dict[str, float]:
    """Per-window pose ratios to constant velocity / no rotation and depth AbsRel of ``module``."""
    rows: dict[str, list[float]] = {"t": [], "r": [], "cv_t": [], "cv_r": []}
    pred_depth, gt_depth = [], []
    for start in range(0, len(target.images) - window + 1, stride):
        idx = torch.arange(start, start + window)
        truth = se3_inverse(target.poses[idx[:1]]) @ target.poses[idx]
        pred = module.predict_window(target.images[idx], target.K)
        t, r = window_errors(pred.poses, truth)
        cv_t, _ = window_errors(constant_velocity(window), truth)
        rows["t"].append(t)
        rows["r"].append(r)
        rows["cv_t"].append(cv_t)
        rows["cv_r"].append(float(torch.rad2deg(rotation_angle(truth[1:, :3, :3])).mean()))
        pred_depth.append(pred.depth)
        gt_depth.append(target.depth[idx])
    mean = {k: statistics.mean(v) for k, v in rows.items()}
    depth = depth_errors(torch.cat(pred_depth), torch.cat(gt_depth), scaling="median")
    return {
        "centre_m": mean["t"],
        "centre_ratio": mean["t"] / mean["cv_t"],
        "rot_deg": mean["r"],
        "rot_ratio": mean["r"] / mean["cv_r"],
        "abs_rel": float(depth["abs_rel"]),
        "a1": float(depth["a1"]),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", default="bench", help="recipe the loop follows (default bench)")
    parser.add_argument("overrides", nargs="*", help="recipe overrides (key=value)")
    parser.add_argument("--checkpoint", default="demo", help="the network (default: the packaged stand-in)")
    parser.add_argument("--steps", type=int, help="optimiser steps (default: the recipe's trainer.max_steps)")
    parser.add_argument("--parts", nargs="+", default=list(PARTS), choices=list(PARTS))
    parser.add_argument("--targets", nargs="+", default=list(TARGETS), choices=list(TARGETS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, help="also write the rows here")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    t0 = time.time()
    overrides = dict(o.split("=", 1) for o in args.overrides)
    base = GPAModule.from_backbone(args.checkpoint, args.recipe, **overrides)
    steps = args.steps or int(base.recipe.trainer.max_steps)
    window = int(base.recipe.eval.window)
    print(f"recipe {args.recipe} {' '.join(args.overrides)}; {steps} steps; window {window}")
    print(
        f"{'target':<26}{'part':<28}{'centre ratio':>13}{'->':>3}{'':>6}{'rot ratio':>11}{'->':>3}"
        f"{'':>6}{'AbsRel':>8}{'->':>3}{'':>7}{'loss first->last 10':>22}"
    )
    rows = []
    for name in args.targets:
        target = render(*TARGETS[name])
        before = score(base, target, window)
        for part in args.parts:
            module = GPAModule.from_backbone(args.checkpoint, args.recipe, **overrides)
            curve = adapt(module, target, part, steps, args.seed)
            after = score(module, target, window)
            first, last = statistics.mean(curve[:10]), statistics.mean(curve[-10:])
            print(
                f"{name:<26}{part + ' ' + PARTS[part]:<28}{before['centre_ratio']:>13.2f}{'->':>3}"
                f"{after['centre_ratio']:>6.2f}{before['rot_ratio']:>11.2f}{'->':>3}"
                f"{after['rot_ratio']:>6.2f}"
                f"{before['abs_rel']:>8.3f}{'->':>3}{after['abs_rel']:>7.3f}{first:>12.4f}->{last:.4f}",
                flush=True,
            )
            rows.append({"target": name, "part": part, "before": before, "after": after, "steps": steps})
    print(f"wall time {time.time() - t0:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0 if all(math.isfinite(r["after"]["abs_rel"]) for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
