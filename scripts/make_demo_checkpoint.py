"""Build ``assets/demo-clear.safetensors``: a tiny VGGT pre-trained *supervised* on clear streets.

This is the toy stand-in for VGGT's supervised pre-training: the tiny network (``VGGTConfig.preset("tiny")``
with camera and depth heads only) learns VGGT's outputs — the 9-number pose encoding and exp-activated
depth with an ``expp1`` confidence, in VGGT's normalised scale — from the exact ground truth of
``clear`` synthetic sequences. ``recipes/demo.yaml`` then adapts it, self-supervised, to another preset.

Losses follow VGGT's training recipe in spirit: L1 on every camera-head iteration (later iterations
weigh more), and the confidence-weighted depth error ``C·|d - d*| - alpha·log C``. Ground truth of a
window is expressed in frame 0's camera and divided by the window's mean valid depth (VGGT normalises
by the mean distance of the points to the first camera).

Usage::

    python scripts/make_demo_checkpoint.py [--minutes 14] [--out src/gpa_adapt/assets/demo-clear.safetensors]
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import torch

from gpa_adapt.backbone import VGGTConfig, build_vggt, extri_intri_to_pose_encoding
from gpa_adapt.backbone.loading import save_backbone
from gpa_adapt.geometry import se3_inverse
from gpa_adapt.synth import render_sequence

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "src" / "gpa_adapt" / "assets" / "demo-clear.safetensors"
SIZE = (56, 168)


def demo_config() -> VGGTConfig:
    """The demo network: the tiny preset with only the camera and depth heads."""
    return VGGTConfig.preset("tiny").with_heads(["camera", "depth"])


def render_training_set(count: int, frames: int, seed: int) -> list:
    """``count`` clear sequences of ``frames`` frames at :data:`SIZE`."""
    return [render_sequence("clear", frames, size=SIZE, seed=seed + i) for i in range(count)]


def sample_batch(
    sequences: list, batch: int, window: int, generator: torch.Generator
) -> dict[str, torch.Tensor]:
    """Random windows (frame step 1 or 2) with VGGT-normalised ground truth.

    Returns ``images (B, S, 3, H, W)``, ``pose_enc (B, S, 9)``, ``depth (B, S, H, W)`` (0 = invalid).
    """
    images, encodings, depths = [], [], []
    for _ in range(batch):
        seq = sequences[int(torch.randint(len(sequences), (1,), generator=generator))]
        step = int(torch.randint(1, 3, (1,), generator=generator))
        start = int(torch.randint(len(seq.images) - (window - 1) * step, (1,), generator=generator))
        idx = torch.arange(start, start + window * step, step)
        poses = seq.gt_poses[idx].double()
        poses = se3_inverse(poses[:1]) @ poses
        depth = seq.depth[idx].double()
        valid = depth > 0
        scale = depth[valid].mean()
        poses[:, :3, 3] /= scale
        w2c = se3_inverse(poses)
        K = seq.K.double().expand(window, 3, 3)
        encodings.append(extri_intri_to_pose_encoding(w2c, K, SIZE).float())
        depths.append((depth / scale).float())
        images.append(seq.images[idx].float())
    return {"images": torch.stack(images), "pose_enc": torch.stack(encodings), "depth": torch.stack(depths)}


def supervised_loss(model: torch.nn.Module, batch: dict[str, torch.Tensor], alpha: float = 0.2) -> tuple:
    """VGGT-style camera + confidence-weighted depth loss; returns ``(total, camera, depth)``."""
    out = model(batch["images"])
    target = batch["pose_enc"]
    iterations = out["pose_enc_list"]
    weights = [0.6 ** (len(iterations) - 1 - i) for i in range(len(iterations))]
    camera = sum(w * (p - target).abs().mean() for w, p in zip(weights, iterations)) / sum(weights)
    depth, conf = out["depth"][..., 0], out["depth_conf"]
    valid = batch["depth"] > 0
    err = (depth - batch["depth"]).abs()
    depth_loss = (conf * err - alpha * torch.log(conf))[valid].mean()
    return 5.0 * camera + depth_loss, camera.detach(), depth_loss.detach()


def train(minutes: float, seed: int, sequences: int, frames: int, log_every: int = 50) -> torch.nn.Module:
    """Pre-train the demo network for a wall-clock budget; returns it in eval mode."""
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    t0 = time.time()
    data = render_training_set(sequences, frames, seed=100 + seed)
    print(f"rendered {sequences} x {frames} frames in {time.time() - t0:.0f} s", flush=True)
    model = build_vggt(demo_config())
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=0.01)
    budget = minutes * 60.0
    start = time.time()
    step = 0
    while time.time() - start < budget:
        progress = (time.time() - start) / budget
        lr = 5e-4 * min(1.0, (step + 1) / 100) * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * progress)))
        for group in optimizer.param_groups:
            group["lr"] = lr
        total, camera, depth = supervised_loss(model, sample_batch(data, 2, 6, generator))
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        if step % log_every == 0:
            print(f"step {step:5d}  lr {lr:.2e}  camera {camera:.4f}  depth {depth:.4f}", flush=True)
        step += 1
    print(f"{step} steps in {time.time() - start:.0f} s", flush=True)
    return model.eval()


def main(argv: list[str] | None = None) -> Path:
    """Command-line entry point; returns the written path."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=14.0, help="training wall-clock budget (default 14)")
    parser.add_argument("--sequences", type=int, default=4, help="clear sequences to render (default 4)")
    parser.add_argument("--frames", type=int, default=40, help="frames per sequence (default 40)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output file (default {DEFAULT_OUT})")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    model = train(args.minutes, args.seed, args.sequences, args.frames)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    size = save_backbone(model, args.out)
    print(f"wrote {args.out} ({size / 1e6:.1f} MB)")
    return args.out


if __name__ == "__main__":
    main()
