"""How precise must a stand-in's correspondence be for its per-window camera centres (issue 20)?

The pre-training's flow probe (``scripts/make_demo_checkpoint.py``'s ``FlowProbe``: a linear layer on
the aggregator's last patch tokens) says where each patch of frame i lands in frame 0. This benchmark
turns those patch correspondences into poses with a classical solver and scores them like the
pre-training's learning curve (its held-out clear turning windows, 6 frames, stride 3): the Sim(3)
camera-centre error as a ratio to constant velocity's and the rotation error as a ratio to assuming
no rotation. Per window, for frames 1..S-1, each valid patch's centre is back-projected with its mean
ground-truth depth into frame i's camera, paired with its landing pixel in frame 0, and
``cv2.solvePnPRansac`` gives frame i's camera-to-frame-0 pose. Rows:

- the network's own camera head (what the stand-in predicts);
- PnP on the flow probe's correspondences (what its aggregator knows about where patches land);
- PnP on the exact patch-flow target (what patch-level correspondence can give at all);
- PnP on the exact target plus Gaussian noise of a few sizes (the flow L1 a stand-in would need for a
  given centre ratio).

Last, the probe's flow L1 on windows of the first training streets (``--train-streets``; the
pre-training's seed 0 renders them) next to the held-out windows': how much of its error is
generalisation rather than capacity.

If the camera head and PnP on the probe agree, the head reads out what the aggregator holds, and the
aggregator's correspondence, not the read-out, bounds the centres; the noise rows say how far.

    python benchmarks/correspondence_pnp.py        # packaged file + its run's probe, ~75 s
    python benchmarks/correspondence_pnp.py --network benchmarks/results/pretrain_w96/w96.safetensors \\
        --probe benchmarks/results/pretrain_w96/flow_probe.safetensors
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from safetensors.torch import load_file
from translation_signal import patch_mean, pretrain_module

from gpa_adapt.backbone.loading import load_backbone
from gpa_adapt.baselines import constant_velocity
from gpa_adapt.geometry import make_se3, pixel_grid, rotation_angle, se3_inverse
from gpa_adapt.metrics import window_pose_errors
from gpa_adapt.synth import render_sequence

ROOT = Path(__file__).resolve().parents[1]
PACKAGED = ROOT / "src" / "gpa_adapt" / "assets" / "demo-clear.safetensors"
PACKAGED_STATE = ROOT / "benchmarks" / "results" / "pretrain_640" / "state.pt"  # its run, probe included
NOISE_PX = (0.25, 0.5, 1.0, 2.0, 3.0)
MAX_DEPTH = 80.0  # metres: patches farther away (distant facades, sky) are left out, as in pre-training


def patch_points(
    valid: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, patch: int
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per frame ``i >= 1``: ``(X (N, 3), centres (N, 2), keep (h, w))``, the kept patches' centres
    back-projected with their mean depth into frame i's camera, the centres in pixels and which patches
    were kept (valid, at least half of the pixels with depth, nearer than :data:`MAX_DEPTH`). Computed
    once per window; :func:`solve_window` pairs them with any flow.

    ``valid (S, h, w)``, ``depth (S, H, W)`` metric (0 = none), ``K (3, 3)`` in pixels of ``(H, W)``."""
    mean_depth, enough = patch_mean(depth.double(), depth > 0, patch)
    pixels = pixel_grid(*depth.shape[-2:], dtype=torch.float64).permute(2, 0, 1)
    centres = torch.nn.functional.avg_pool2d(pixels, patch).permute(1, 2, 0).numpy()
    inverse_K = np.linalg.inv(K.double().numpy())
    keep = (valid & enough & (mean_depth < MAX_DEPTH)).numpy()
    out = []
    for i in range(1, len(valid)):
        kept = centres[keep[i]]
        rays = np.c_[kept, np.ones(len(kept))] @ inverse_K.T
        out.append((rays * mean_depth[i].numpy()[keep[i]][:, None], kept, keep[i]))
    return out


def solve_window(
    flow: torch.Tensor,
    points: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    K: torch.Tensor,
    patch: int,
    threshold_px: float = 3.0,
) -> torch.Tensor | None:
    """Camera-to-frame-0 poses ``(S, 4, 4)`` (frame 0 = identity) by RANSAC PnP from
    :func:`patch_points` and their landing pixels in frame 0 (``flow (S, h, w, 2)``, in patches;
    reprojection threshold in pixels); ``None`` when a frame has under 6 patches or no solution."""
    poses = [torch.eye(4, dtype=torch.float64)]
    camera = K.double().numpy()
    flow = flow.double().numpy()
    for i, (X, centres, keep) in enumerate(points, start=1):
        if len(X) < 6:
            return None
        landing = centres + flow[i][keep] * patch
        found, rvec, tvec, _ = cv2.solvePnPRansac(
            X, landing, camera, None, reprojectionError=threshold_px, iterationsCount=200
        )
        if not found:
            return None
        rotation, _ = cv2.Rodrigues(rvec)
        poses.append(make_se3(torch.from_numpy(rotation), torch.from_numpy(tvec[:, 0])))
    return torch.stack(poses)


def load_probe(path: Path, width: int) -> torch.nn.Linear:
    """The flow probe's linear layer from a safetensors file or a pre-training state's ``flow_probe``."""
    if path.suffix == ".safetensors":
        weights = load_file(path)
    else:
        weights = torch.load(path, map_location="cpu", weights_only=True)["flow_probe"]
    linear = torch.nn.Linear(2 * width, 2)
    linear.load_state_dict({k.removeprefix("linear."): v.float() for k, v in weights.items()})
    return linear


class StandIn:
    """A packaged stand-in with its flow probe: ``predict(images (1, S, 3, H, W))`` gives the camera
    head's ``pose_enc (1, S, 9)`` and the probe's ``flow (S, h, w, 2)`` (patches) from one pass."""

    def __init__(self, network: Path, probe: Path) -> None:
        self.model = load_backbone(network, dtype=torch.float32, heads=("camera", "depth")).eval()
        self.patch = self.model.config.aggregator.patch_size
        self.linear = load_probe(probe, self.model.config.aggregator.embed_dim)
        self._tokens: list[torch.Tensor] = []
        self.model.aggregator.register_forward_hook(lambda m, i, output: self._tokens.append(output[0][-1]))

    @torch.no_grad()
    def predict(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self._tokens.clear()
        encoding = self.model(images)["pose_enc"].float()
        patches = self._tokens[-1][0, :, self.model.aggregator.patch_start_idx :].float()
        rows = images.shape[-2] // self.patch
        return encoding, self.linear(patches).reshape(images.shape[1], rows, -1, 2)


def flow_errors(flow: torch.Tensor, item: dict[str, torch.Tensor], patch: int) -> torch.Tensor:
    """L1 flow errors (px) of every valid patch of frames 1.. against the window's exact target."""
    return (flow - item["flow"]).abs().sum(-1)[1:][item["flow_valid"][1:]] * patch


def windows(seq, patch: int, window: int = 6, stride: int = 3):
    """``(item, truth)`` per window of ``seq``: the pre-training's targets (plus the window's
    :func:`patch_points` as ``points``) and camera-to-frame-0 poses."""
    pretrain = pretrain_module()
    for start in range(0, len(seq.images) - window + 1, stride):
        idx = torch.arange(start, start + window)
        images, depth, gt_poses = seq.images[idx].float(), seq.depth[idx], seq.gt_poses[idx]
        item = pretrain.window_targets(images, depth, gt_poses, seq.K, True, patch)
        item["points"] = patch_points(item["flow_valid"], depth, seq.K, patch)
        yield item, se3_inverse(gt_poses[:1].double()) @ gt_poses.double()


def score(
    stand_in: StandIn, sequences, window: int = 6, noise_px=(), threshold_px: float = 3.0
) -> dict[str, float]:
    """Mean centre error (m), rotation error (deg), their ratios (to constant velocity's centres, to
    no rotation) and flow L1s (px) of every row of the module docstring, over the windows of
    ``sequences`` (``(seed, sequence)`` pairs; the seed only seeds the noise)."""
    pretrain = pretrain_module()
    patch = stand_in.patch
    rows: dict[str, list[float]] = {}
    flows: dict[str, list[torch.Tensor]] = {}

    def add(name: str, poses: torch.Tensor | None, truth: torch.Tensor) -> None:
        centre, rotation = window_pose_errors(poses, truth) if poses is not None else (float("nan"),) * 2
        rows.setdefault(f"{name}_centre", []).append(centre)
        rows.setdefault(f"{name}_rotation", []).append(rotation)

    for seed, seq in sequences:
        for item, truth in windows(seq, patch, window):
            encoding, flow = stand_in.predict(item["images"][None])
            add("network", pretrain.encoding_poses(encoding)[0], truth)
            add("probe", solve_window(flow, item["points"], seq.K, patch, threshold_px), truth)
            add("exact", solve_window(item["flow"], item["points"], seq.K, patch, threshold_px), truth)
            flows.setdefault("probe", []).append(flow_errors(flow, item, patch))
            generator = torch.Generator().manual_seed(1000 * seed + len(rows["exact_centre"]))
            for sigma in noise_px:
                noisy = item["flow"] + sigma / patch * torch.randn(item["flow"].shape, generator=generator)
                add(f"noise{sigma}", solve_window(noisy, item["points"], seq.K, patch, threshold_px), truth)
                flows.setdefault(f"noise{sigma}", []).append(flow_errors(noisy, item, patch))
            cv = torch.from_numpy(constant_velocity(len(truth)))
            rows.setdefault("cv_centre", []).append(window_pose_errors(cv, truth)[0])
            turned = torch.rad2deg(rotation_angle(truth[1:, :3, :3]))
            rows.setdefault("no_rotation", []).append(float(turned.mean()))
    mean = {k: statistics.fmean(v) for k, v in rows.items()}
    mean.update({f"{k}_flow_l1": float(torch.cat(v).mean()) for k, v in flows.items()})
    for name in ["network", "probe", "exact", *(f"noise{s}" for s in noise_px)]:
        mean[f"{name}_centre_ratio"] = mean[f"{name}_centre"] / mean["cv_centre"]
        mean[f"{name}_rotation_ratio"] = mean[f"{name}_rotation"] / mean["no_rotation"]
    mean["windows"] = len(rows["cv_centre"])
    return mean


def budget(stand_in: StandIn, noise_px=NOISE_PX, threshold_px: float = 3.0) -> dict[str, float]:
    """:func:`score` on the pre-training's held-out learning-curve windows, with the noise rows."""
    pretrain = pretrain_module()
    routes = [("junctions", "curves")[i % 2] for i in range(len(pretrain.CURVE_SEEDS))]
    sequences = (
        (seed, render_sequence("clear", 60, size=pretrain.SIZE, seed=seed, route=route, stops=0))
        for seed, route in zip(pretrain.CURVE_SEEDS, routes)
    )
    return score(stand_in, sequences, pretrain.CURVE_WINDOW, noise_px, threshold_px)


def training_streets(stand_in: StandIn, streets: int, threshold_px: float = 3.0) -> dict[str, float]:
    """:func:`score` on windows of the first ``streets`` streets the pre-training rendered (seed 0):
    next to the held-out values it says how much of the error is generalisation, not capacity."""
    pretrain = pretrain_module()
    data = pretrain.render_training_set(streets, 60, seed=100)
    return score(stand_in, enumerate(data, start=100), threshold_px=threshold_px)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--network", type=Path, default=PACKAGED, help="packaged stand-in (safetensors)")
    parser.add_argument(
        "--probe", type=Path, default=PACKAGED_STATE, help="its flow probe: safetensors or a state.pt"
    )
    parser.add_argument("--threshold", type=float, default=3.0, help="RANSAC reprojection threshold (px)")
    parser.add_argument("--train-streets", type=int, default=12, help="also the probe on N training streets")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(1)
    cv2.setRNGSeed(0)
    for path in (args.network, args.probe):
        if not path.is_file():
            parser.error(f"no such file: {path}")
    stand_in = StandIn(args.network, args.probe)
    m = budget(stand_in, threshold_px=args.threshold)
    print(f"{args.network.name} + probe {args.probe.name}: {m['windows']} held-out windows")
    columns = ("poses from", "flow L1 (px)", "centres (m)", "/ constant velocity")
    columns += ("rotation (deg)", "/ no rotation")
    print("| " + " | ".join(columns) + " |")
    print("|---|---|---|---|---|---|")

    def line(label: str, name: str, l1: str) -> None:
        print(
            f"| {label} | {l1} | {m[f'{name}_centre']:.4f} | {m[f'{name}_centre_ratio']:.2f} | "
            f"{m[f'{name}_rotation']:.3f} | {m[f'{name}_rotation_ratio']:.3f} |"
        )

    line("camera head", "network", "-")
    line("PnP on the flow probe", "probe", f"{m['probe_flow_l1']:.2f}")
    line("PnP on the exact patch flow", "exact", "0")
    for sigma in NOISE_PX:
        line(f"PnP on exact + N(0, {sigma} px)", f"noise{sigma}", f"{m[f'noise{sigma}_flow_l1']:.2f}")
    print(f"constant velocity centres {m['cv_centre']:.4f} m; no rotation {m['no_rotation']:.3f} deg")
    if args.train_streets:
        trained = training_streets(stand_in, args.train_streets, args.threshold)
        print(
            f"first {args.train_streets} training streets: flow probe L1 {trained['probe_flow_l1']:.2f} px "
            f"(held out {m['probe_flow_l1']:.2f}), centres / constant velocity: camera head "
            f"{trained['network_centre_ratio']:.2f} (held out {m['network_centre_ratio']:.2f}), "
            f"PnP on the probe {trained['probe_centre_ratio']:.2f} (held out {m['probe_centre_ratio']:.2f})"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
