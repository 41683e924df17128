"""Does the GPA objective point at the true poses, and can a descent from the network's poses get there?

Issue 20's part (b) (``benchmarks/adaptation_parts.py``) trains the network's pose path with the depth
given: rotation improves on every target, the per-window camera centres on one or two of three. This
benchmark separates the objective from the network on the same targets and windows (6 frames, stride 3
for the preference, 9 for the descent):

1. **Preference**: the reconstruction part of the loss (``parts["recon"]``; the pose auxiliaries are
   left out because ground truth has no reversed pass to disagree with) at the network's poses and at
   the ground-truth poses, once with the ground-truth depth (no confidence) and once with the
   network's own depth and confidence (ground-truth translations rescaled to the network's median
   depth). Counts the windows where the truth costs less.
2. **Descent**: free per-frame poses (frames 1..5, rotation on the left in so(3), translation added),
   initialised at the network's, optimised with Adam on the loss with the ground-truth depth: plain
   (``--stages 0``) or coarse to fine (``--stages 4 2 0``: the loss's images blurred by sigma 4, then
   2, then sharp, the same number of steps each). Reports the per-window centre error after a Sim(3)
   fit (m) and the rotation error (degrees), before and after.

    python benchmarks/objective_oracle.py                          # packaged file, both parts
    python benchmarks/objective_oracle.py --checkpoint FILE --skip-descent
    python benchmarks/objective_oracle.py --stages 0 --steps 200   # plain descent
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from adaptation_parts import TARGETS, Target, render, window_truth

from gpa_adapt.adapt import GPAModule
from gpa_adapt.geometry import make_se3, se3_inverse, so3_exp
from gpa_adapt.losses.blur import gaussian_blur
from gpa_adapt.metrics import window_pose_errors

WINDOW = 6


def window_loss(module: GPAModule, images, K, depth, conf, poses):
    """The module's loss on one window ``(1, S, 3, H, W)`` with the given depth and poses (data-set K,
    no reversed pass: ``poses_reverse`` = ``poses``; the auto-mask's noise seeded)."""
    torch.manual_seed(0)
    batch = {"images": images, "intrinsics": K, "pred_intrinsics": K, "depth": depth, "conf": conf}
    batch.update(poses=poses, poses_reverse=poses)
    return module.loss_fn(batch)


@torch.no_grad()
def preference(module: GPAModule, target: Target) -> dict[str, int | float]:
    """Windows (stride 3) where the truth's reconstruction is cheaper, with GT and with network depth."""
    wins = {"gt_depth": 0, "net_depth": 0}
    costs: dict[str, list[float]] = {
        k: [] for k in ("gt_depth/net", "gt_depth/gt", "net_depth/net", "net_depth/gt")
    }
    starts = range(0, len(target.images) - WINDOW + 1, 3)
    for start in starts:
        idx = torch.arange(start, start + WINDOW)
        images, K = target.images[idx][None], target.K[None]
        out = module(images, K)
        gt_poses, gt_depth = window_truth(target, idx)
        valid = gt_depth > 0
        scaled = gt_poses.clone()
        scaled[:, :3, 3] *= float(out.depth[0][valid].median() / gt_depth[valid].median())
        pairs = {
            "gt_depth": ((gt_depth[None], None), out.poses, gt_poses[None]),
            "net_depth": ((out.depth, out.conf), out.poses, scaled[None]),
        }
        for name, ((depth, conf), net_poses, true_poses) in pairs.items():
            at_net = float(window_loss(module, images, K, depth, conf, net_poses).parts["recon"])
            at_truth = float(window_loss(module, images, K, depth, conf, true_poses).parts["recon"])
            costs[f"{name}/net"].append(at_net)
            costs[f"{name}/gt"].append(at_truth)
            wins[name] += at_truth < at_net
    row: dict[str, int | float] = {"windows": len(starts), **wins}
    row.update({k: statistics.mean(v) for k, v in costs.items()})
    return row


def descend(module: GPAModule, target: Target, start: int, stages: list[float], steps: int, lr: float):
    """Free-pose descent on one window from the network's poses; returns (before, after) errors."""
    idx = torch.arange(start, start + WINDOW)
    images, K = target.images[idx][None], target.K[None]
    _, gt_depth = window_truth(target, idx)
    truth = se3_inverse(target.poses[idx[:1]]) @ target.poses[idx]
    with torch.no_grad():
        init = module(images, K).poses[0]
    rotation = torch.zeros(WINDOW - 1, 3, requires_grad=True)
    translation = torch.zeros(WINDOW - 1, 3, requires_grad=True)

    def poses() -> torch.Tensor:
        rest = make_se3(so3_exp(rotation) @ init[1:, :3, :3], init[1:, :3, 3] + translation)
        return torch.cat([init[:1], rest])[None]

    optimiser = torch.optim.Adam([rotation, translation], lr=lr)
    b, s, c, h, w = images.shape
    for sigma in stages:
        level = (
            images
            if sigma == 0
            else gaussian_blur(images.reshape(b * s, c, h, w), sigma).reshape(images.shape)
        )
        for _ in range(steps):
            optimiser.zero_grad()
            window_loss(module, level, K, gt_depth[None], None, poses()).total.backward()
            optimiser.step()
    before = window_pose_errors(init.double(), truth)
    after = window_pose_errors(poses()[0].detach().double(), truth)
    return before, after


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default="demo", help="the network (default: the packaged stand-in)")
    parser.add_argument("--recipe", default="bench", help="recipe whose loss is read (default bench)")
    parser.add_argument("--targets", nargs="+", default=list(TARGETS), choices=list(TARGETS))
    parser.add_argument(
        "--stages", nargs="+", type=float, default=[4.0, 2.0, 0.0], help="blur sigmas, in order"
    )
    parser.add_argument("--steps", type=int, default=100, help="Adam steps per stage (default 100)")
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--skip-descent", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    t0 = time.time()
    module = GPAModule.from_backbone(args.checkpoint, args.recipe)
    module.eval()
    print(f"checkpoint {args.checkpoint}; recipe {args.recipe}; windows of {WINDOW}")
    targets = {name: render(*TARGETS[name]) for name in args.targets}
    print(f"{'target':<26}{'windows':>8}{'truth cheaper, GT depth':>25}{'truth cheaper, net depth':>26}")
    for name, target in targets.items():
        row = preference(module, target)
        print(
            f"{name:<26}{row['windows']:>8}{row['gt_depth']:>14}"
            f" ({row['gt_depth/gt']:.4f} vs {row['gt_depth/net']:.4f}){row['net_depth']:>12}"
            f" ({row['net_depth/gt']:.4f} vs {row['net_depth/net']:.4f})",
            flush=True,
        )
    if not args.skip_descent:
        print(f"descent: stages {args.stages}, {args.steps} steps each, lr {args.lr}")
        print(f"{'target':<26}{'windows':>8}{'centre m':>18}{'better':>8}{'rot deg':>16}{'better':>8}")
        for name, target in targets.items():
            rows = [
                descend(module, target, start, args.stages, args.steps, args.lr)
                for start in range(0, len(target.images) - WINDOW + 1, 9)
            ]
            t_before = statistics.mean(b[0] for b, _ in rows)
            t_after = statistics.mean(a[0] for _, a in rows)
            r_before = statistics.mean(b[1] for b, _ in rows)
            r_after = statistics.mean(a[1] for _, a in rows)
            print(
                f"{name:<26}{len(rows):>8}{t_before:>9.3f} -> {t_after:.3f}"
                f"{sum(a[0] < b[0] for b, a in rows):>8}{r_before:>8.2f} -> {r_after:.2f}"
                f"{sum(a[1] < b[1] for b, a in rows):>8}",
                flush=True,
            )
    print(f"wall time {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
