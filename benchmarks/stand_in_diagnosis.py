"""Why adapting the packaged stand-in does not beat constant velocity: three measurements.

1. **Per-window accuracy.** Every 6-frame window (stride 3) of held-out ``clear`` turning routes and
   of the demo target, read by the packaged network (VGGT reading) and by constant velocity
   (identity rotations, equal steps along z): camera-centre error after a per-window Sim(3) fit to
   ground truth and mean rotation error relative to frame 0. Chained ATE can only beat constant
   velocity if the windows do.
2. **Basin of the GPA objective** (``GPALoss()``, the paper's full loss) at the demo resolution: with
   the *exact* depth of a rendered window on the turn, free per-frame poses are optimised from ground
   truth perturbed by k degrees (random axes, plus 10 % translation noise) and from the
   constant-velocity start. It says how close a network's poses must already be for the
   self-supervised signal to pull them to the truth.
3. **What adaptation could reach per window**: the same optimisation started from the network's
   poses with the network's own depth held fixed.
4. With ``--adapted RUN/adapted.safetensors`` (e.g. the demo's): per-window accuracy on the demo
   target before and after adaptation (GPA reading, data-set K), and how well each window's
   translation scale agrees with its depth scale (``log(s_trans / s_depth)``: Sim(3) scale of the
   camera centres against the median ground-truth / predicted depth ratio). Chaining fixes each
   window's scale from depth, so a spread in this ratio becomes step-length jitter in the trajectory.
5. With ``--scale-scan``: can ``GPALoss()`` tell a window's translation scale from the network's own
   depth? Per window, the network's translations are multiplied by ``exp(a)`` over a grid and the
   loss's argmin ``a*`` is compared with the correction ground truth asks for, ``log(s_trans /
   s_depth)``, with the loss at the network's size and at twice it (``data.loss_scale=2``: frames
   rendered at 2x, the network fed their area-downsampled copy, depth upsampled).

    python benchmarks/stand_in_diagnosis.py           # about 4 minutes on 1 thread
    python benchmarks/stand_in_diagnosis.py --quick   # fewer windows and iterations
    python benchmarks/stand_in_diagnosis.py --adapted runs/demo/adapted.safetensors
    python benchmarks/stand_in_diagnosis.py --checkpoint probe.safetensors   # another stand-in
    python benchmarks/stand_in_diagnosis.py --windows-only --scale-scan      # sections 1 and 5

Ratios are network / constant velocity, measured in the same process.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from gpa_adapt.adapt import GPAModule
from gpa_adapt.baselines import constant_velocity
from gpa_adapt.geometry import make_se3, rotation_angle, se3_inverse, so3_exp
from gpa_adapt.geometry.sim3 import umeyama
from gpa_adapt.losses import GPALoss
from gpa_adapt.metrics import window_pose_errors
from gpa_adapt.synth import render_sequence

SIZE = (56, 168)
HELD_OUT = (("clear", "junctions", 9001), ("clear", "curves", 9002))
DEMO = ("snow", "junctions", 7)
WINDOW = 6


def render(target: tuple[str, str, int], frames: int = 60):
    preset, route, seed = target
    return render_sequence(preset, frames, size=SIZE, seed=seed, route=route, stops=0)


def per_window(module: GPAModule, seq, stride: int) -> dict[str, list[float]]:
    rows: dict[str, list[float]] = {"net_t": [], "net_r": [], "cv_t": [], "cv_r": []}
    for start in range(0, len(seq.images) - WINDOW + 1, stride):
        idx = torch.arange(start, start + WINDOW)
        truth = se3_inverse(seq.poses[idx[:1]]) @ seq.poses[idx]
        pred = module.predict_window(seq.images[idx])
        for tag, poses in (("net", pred.poses), ("cv", torch.from_numpy(constant_velocity(WINDOW)))):
            t, r = window_pose_errors(poses, truth)
            rows[f"{tag}_t"].append(t)
            rows[f"{tag}_r"].append(r)
    return rows


def scale_agreement(module: GPAModule, seq, stride: int) -> dict[str, list[float]]:
    """Per window (GPA reading, data-set K): centre error, rotation error, log(s_trans / s_depth)."""
    rows: dict[str, list[float]] = {"t": [], "r": [], "log_ratio": []}
    for start in range(0, len(seq.images) - WINDOW + 1, stride):
        idx = torch.arange(start, start + WINDOW)
        truth = se3_inverse(seq.poses[idx[:1]]) @ seq.poses[idx]
        pred = module.predict_window(seq.images[idx], seq.K.float())
        t, r = window_pose_errors(pred.poses, truth)
        s_trans = float(umeyama(pred.poses[:, :3, 3].double(), truth[:, :3, 3]).s)
        gt_depth, depth = seq.depth[idx].double(), pred.depth.double()
        valid = gt_depth > 0
        s_depth = float((gt_depth[valid] / depth[valid]).median())
        rows["t"].append(t)
        rows["r"].append(r)
        rows["log_ratio"].append(math.log(s_trans / s_depth))
    return rows


SCAN_LOGS = torch.linspace(-1.5, 2.0, 29)


def scale_scan(predict, target: tuple[str, str, int], loss_scale: int, stride: int) -> dict[str, list[float]]:
    """Per window: ``need`` = log(s_trans / s_depth) and ``argmin`` = the loss's preferred log scale.

    ``predict(images (1, S, 3, h, w), K (1, 3, 3), idx)`` returns ``poses (S, 4, 4)``, ``depth (1, S, h,
    w)`` and ``conf (1, S, h, w)`` at the network's size ``(56, 168)``; the loss runs at ``loss_scale``
    times it. ``idx`` (the window's frames) lets an oracle answer with ground truth.
    """
    import torch.nn.functional as F

    from gpa_adapt.adapt.module import downsample_window, upsample_map

    preset, route, seed = target
    size = (SIZE[0] * loss_scale, SIZE[1] * loss_scale)
    seq = render_sequence(preset, 60, size=size, seed=seed, route=route, stops=0)
    loss, rows = GPALoss(), {"need": [], "argmin": []}
    for start in range(0, len(seq.images) - WINDOW + 1, stride):
        idx = torch.arange(start, start + WINDOW)
        truth = se3_inverse(seq.poses[idx[:1]]) @ seq.poses[idx]
        images, K = seq.images[idx][None].float(), seq.K.float()[None]
        with torch.no_grad():
            poses, depth, conf = predict(*downsample_window(images, K, loss_scale), idx)
            gt = F.interpolate(seq.depth[idx][:, None].double(), size=SIZE, mode="nearest")[:, 0]
            valid = gt > 0
            s_trans = float(umeyama(poses[:, :3, 3].double(), truth[:, :3, 3]).s)
            s_depth = float((gt[valid] / depth[0].double()[valid]).median())
            batch = {"images": images, "intrinsics": K}
            batch["depth"], batch["conf"] = upsample_map(depth, size), upsample_map(conf, size)
            values = []
            for log_scale in SCAN_LOGS:
                scaled = poses.clone()
                scaled[:, :3, 3] *= math.exp(float(log_scale))
                values.append(float(loss({**batch, "poses": scaled[None]}).total))
        rows["need"].append(math.log(s_trans / s_depth))
        rows["argmin"].append(float(SCAN_LOGS[int(torch.tensor(values).argmin())]))
    return rows


def network_predict(module: GPAModule):
    """:func:`scale_scan`'s ``predict`` for a module's GPA reading."""

    def predict(images, K, idx):
        out = module(images, K)
        return out.poses[0], out.depth, out.conf

    return predict


def optimise_poses(batch: dict, start: torch.Tensor, truth: torch.Tensor, iters: int) -> tuple:
    """Free per-frame corrections of ``start (S, 4, 4)`` (frame 0 fixed) under ``GPALoss()``."""
    loss = GPALoss()
    xi = torch.zeros(start.shape[0] - 1, 6, requires_grad=True)
    optimiser = torch.optim.Adam([xi], lr=3e-3)

    def poses() -> torch.Tensor:
        return torch.cat([start[:1], start[1:] @ make_se3(so3_exp(xi[:, :3]), xi[:, 3:])])

    for _ in range(iters):
        optimiser.zero_grad()
        loss({**batch, "poses": poses()[None]}).total.backward()
        optimiser.step()
    return window_pose_errors(start, truth), window_pose_errors(poses().detach(), truth)


def perturbed(truth: torch.Tensor, degrees: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    axes = torch.randn(truth.shape[0] - 1, 3, generator=g)
    axes = axes / axes.norm(dim=-1, keepdim=True) * torch.deg2rad(torch.tensor(degrees))
    out = truth.clone()
    out[1:, :3, :3] = truth[1:, :3, :3] @ so3_exp(axes)
    step = float(truth[1, :3, 3].norm())
    out[1:, :3, 3] += 0.1 * step * torch.randn(truth.shape[0] - 1, 3, generator=g)
    return out


def print_scale_scan(module: GPAModule, stride: int) -> None:
    print("\n5. translation scale the loss prefers vs the one ground truth asks for (log, per window)")
    header = f"{'loss size':>10}{'need sd':>9}{'argmin sd':>11}{'corr':>7}{'sd(need - argmin)':>19}"
    print(f"   {'target':<26}{header}")
    for target in (DEMO, *HELD_OUT):
        for loss_scale in (1, 2):
            rows = scale_scan(network_predict(module), target, loss_scale, stride)
            need, best = torch.tensor(rows["need"]), torch.tensor(rows["argmin"])
            corr = float(torch.corrcoef(torch.stack([need, best]))[0, 1])
            label = "/".join(map(str, target))
            print(
                f"   {label:<26}{f'x{loss_scale}':>10}{float(need.std()):>9.2f}{float(best.std()):>11.2f}"
                f"{corr:>7.2f}{float((need - best).std()):>19.2f}"
            )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="stride 6, 100 iterations")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--start", type=int, default=14, help="first frame of the basin window")
    parser.add_argument("--checkpoint", default="demo", help="the stand-in to diagnose (default: packaged)")
    parser.add_argument("--windows-only", action="store_true", help="only section 1 (seconds)")
    parser.add_argument("--scale-scan", action="store_true", help="section 5 (about 3 minutes)")
    parser.add_argument("--adapted", help="an exported adapted checkpoint of the demo target (section 4)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    stride, iters = (6, 100) if args.quick else (3, 300)
    t0 = time.time()
    vggt_reading = GPAModule.from_backbone(args.checkpoint, "bench", **{"heads.mode": "vggt"})
    print("1. per-window accuracy (6 frames), mean over windows: network (VGGT reading) vs constant velocity")
    header = f"{'centre m: net':>14}{'cv':>8}{'ratio':>7}{'rot deg: net':>14}{'cv':>7}{'ratio':>7}"
    print(f"   {'target':<34}{header}")
    for target in (*HELD_OUT, DEMO):
        rows = {k: statistics.mean(v) for k, v in per_window(vggt_reading, render(target), stride).items()}
        label = "/".join(map(str, target)) + (" (demo)" if target == DEMO else " (held out)")
        print(
            f"   {label:<34}{rows['net_t']:>14.3f}{rows['cv_t']:>8.3f}{rows['net_t'] / rows['cv_t']:>7.1f}"
            f"{rows['net_r']:>14.2f}{rows['cv_r']:>7.2f}{rows['net_r'] / rows['cv_r']:>7.2f}"
        )
    if args.scale_scan:
        print_scale_scan(GPAModule.from_backbone(args.checkpoint, "bench"), 12 if args.quick else 6)
    if args.windows_only:
        return 0

    seq = render(DEMO)
    idx = torch.arange(args.start, args.start + WINDOW)
    truth = (se3_inverse(seq.poses[idx[:1]]) @ seq.poses[idx]).float()
    depth = seq.depth[idx].float()
    scale = float(depth[depth > 0].mean())
    truth[:, :3, 3] /= scale
    images, K = seq.images[idx][None].float(), seq.K.float()[None]
    exact_depth = torch.where(depth > 0, depth / scale, torch.full_like(depth, 80.0))  # sky: far
    exact = {"images": images, "depth": exact_depth[None], "intrinsics": K}
    turn = float(torch.rad2deg(rotation_angle(truth[-1, :3, :3])))
    print(
        f"\n2. GPALoss basin, exact depth, frames {args.start}-{args.start + WINDOW - 1} of the demo "
        f"target ({turn:.1f} deg of turn), {iters} Adam steps"
    )
    print(f"   {'start':<30}{'rot deg before':>16}{'after':>8}{'centre m before':>17}{'after':>9}")
    cv = torch.from_numpy(constant_velocity(WINDOW)).float()
    cv[:, 2, 3] *= float(truth[-1, :3, 3].norm()) / (WINDOW - 1)
    starts = [(f"truth + {d:g} deg", perturbed(truth, d, seed=0)) for d in (1.0, 2.0, 4.0, 8.0)]
    for label, start in [*starts, ("constant velocity", cv)]:
        (t0_, r0), (t1, r1) = optimise_poses(exact, start, truth, iters)
        print(f"   {label:<30}{r0:>16.2f}{r1:>8.2f}{t0_ * scale:>17.3f}{t1 * scale:>9.3f}")

    gpa_reading = GPAModule.from_backbone(args.checkpoint, "bench")
    with torch.no_grad():
        out = gpa_reading(images, K)
    own = {"images": images, "depth": out.depth, "conf": out.conf, "intrinsics": K}
    (t0_, r0), (t1, r1) = optimise_poses(own, out.poses[0], truth, iters)
    print("\n3. the same window, the network's own depth (GPA reading) held fixed, from its poses")
    print(f"   rot {r0:.2f} -> {r1:.2f} deg, Sim(3) centre error {t0_ * scale:.3f} -> {t1 * scale:.3f} m")
    if args.adapted:
        print("\n4. demo target per window, GPA reading: before vs after adaptation")
        print(f"   {'model':<12}{'centre m':>10}{'rot deg':>9}{'log(s_t/s_d) mean':>19}{'std':>7}")
        for label, module in (("before_gpa", gpa_reading), ("after", GPAModule.from_exported(args.adapted))):
            rows = scale_agreement(module, seq, stride)
            print(
                f"   {label:<12}{statistics.mean(rows['t']):>10.3f}{statistics.mean(rows['r']):>9.2f}"
                f"{statistics.mean(rows['log_ratio']):>+19.3f}{statistics.stdev(rows['log_ratio']):>7.3f}"
            )
    print(f"\nwall time {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
