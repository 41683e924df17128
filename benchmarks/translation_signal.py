"""How many pixels of an image does a window's translation move, next to its rotation (issue 20)?

The stand-in learns in-window rotation and not the steps between its frames. This measures the
signal each has in the images it reads: for every frame i of held-out ``clear`` turning windows
(the pre-training's learning-curve streets), every pixel with depth is carried into frame 0 by the
exact depth and pose and its displacement split in two parts,

- rotation: ``project(K, R_i X) - pixel`` (where the pixel would land if the camera only turned),
- translation: ``project(K, R_i X + t_i) - project(K, R_i X)`` (what the step adds),

each as the L1 norm ``|du| + |dv|`` in pixels of the image, pooled over 14-pixel patches the way
``scripts/make_demo_checkpoint.py``'s ``patch_flow`` target is (mean over a patch's valid pixels).
The same is printed at twice the resolution (the pixels, and the signal in 14-pixel tokens, double;
four times the tokens per frame, as a 7-pixel patch at the stand-in's size), next to the flow probe's
held-out error from the committed pre-training curve (``benchmarks/results/pretrain/curve.csv``,
patches x patch size), so one table says whether the tokens a network reads can resolve the steps.

    python benchmarks/translation_signal.py            # about 20 s
"""

from __future__ import annotations

import argparse
import csv
import statistics
from pathlib import Path

import torch

from gpa_adapt.geometry import backproject, pixel_grid, project, se3_inverse
from gpa_adapt.synth import render_sequence

SIZE = (56, 168)
PATCH = 14
WINDOW = 6
STREETS = (("junctions", 9101), ("curves", 9102), ("junctions", 9103), ("curves", 9104))
MAX_DEPTH = 80.0
CURVE = Path(__file__).resolve().parent / "results" / "pretrain" / "curve.csv"


def displacement_parts(
    depth: torch.Tensor, poses: torch.Tensor, K: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rotation and translation parts of where each pixel of each frame lands in frame 0.

    ``depth (S, H, W)`` metric (0 = none), ``poses (S, 4, 4)`` camera-to-world, ``K (3, 3)``.
    Returns ``rotation (S, H, W)`` and ``translation (S, H, W)`` L1 displacements in pixels and the
    ``valid (S, H, W)`` mask (depth below :data:`MAX_DEPTH`, in front of frame 0's camera).
    """
    depth, poses, K = depth.double(), poses.double(), K.double()
    relative = se3_inverse(poses[:1]) @ poses
    points = backproject(depth, K)
    turned = torch.einsum("sij,shwj->shwi", relative[:, :3, :3], points)
    moved = turned + relative[:, None, None, :3, 3]
    uv_turned, z_turned = project(turned, K)
    uv_moved, z_moved = project(moved, K)
    pixels = pixel_grid(*depth.shape[-2:], dtype=depth.dtype)
    valid = (depth > 0) & (depth < MAX_DEPTH) & (z_turned > 1e-3) & (z_moved > 1e-3)
    rotation = (uv_turned - pixels).abs().sum(-1)
    translation = (uv_moved - uv_turned).abs().sum(-1)
    return rotation, translation, valid


def patch_mean(values: torch.Tensor, valid: torch.Tensor, patch: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(S, h, w)`` mean of ``values`` over each patch's valid pixels and ``(S, h, w)`` validity
    (at least half of the patch valid), as ``patch_flow`` pools its target."""
    weight = valid.double()[:, None]
    count = torch.nn.functional.avg_pool2d(weight, patch)[:, 0]
    total = torch.nn.functional.avg_pool2d((values * valid)[:, None], patch)[:, 0]
    return total / count.clamp_min(1e-9), count >= 0.5


def measure(scale: int, frames: int = 60) -> dict[int, dict[str, float]]:
    """Per frame offset k = 1..WINDOW-1: median rotation and translation displacement (pixels and
    :data:`PATCH`-pixel patches) over the patches of every window (stride 3), rendered at ``scale``
    times :data:`SIZE`."""
    size = (SIZE[0] * scale, SIZE[1] * scale)
    patch = PATCH
    rows: dict[int, dict[str, list[float]]] = {k: {"rot": [], "trans": []} for k in range(1, WINDOW)}
    for route, seed in STREETS:
        seq = render_sequence("clear", frames, size=size, seed=seed, route=route, stops=0)
        for start in range(0, frames - WINDOW + 1, 3):
            idx = torch.arange(start, start + WINDOW)
            rotation, translation, valid = displacement_parts(seq.depth[idx], seq.gt_poses[idx], seq.K)
            rot_patch, ok = patch_mean(rotation, valid, patch)
            trans_patch, _ = patch_mean(translation, valid, patch)
            for k in range(1, WINDOW):
                rows[k]["rot"].extend(rot_patch[k][ok[k]].tolist())
                rows[k]["trans"].extend(trans_patch[k][ok[k]].tolist())
    return {
        k: {
            "rotation_px": statistics.median(v["rot"]),
            "translation_px": statistics.median(v["trans"]),
            "translation_p90_px": statistics.quantiles(v["trans"], n=10)[-1],
            "translation_patches": statistics.median(v["trans"]) / patch,
        }
        for k, v in rows.items()
    }


def probe_error(path: Path = CURVE) -> tuple[int, float, float] | None:
    """``(step, flow L1, prior flow L1)`` of the last curve row with a flow probe, in patches."""
    if not path.is_file():
        return None
    with path.open() as handle:
        rows = [r for r in csv.DictReader(handle) if r.get("flow_l1")]
    if not rows:
        return None
    last = rows[-1]
    return int(last["step"]), float(last["flow_l1"]), float(last["flow_l1_prior"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scales", type=int, nargs="+", default=[1, 2], help="multiples of 56x168")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    probe = probe_error()
    for scale in args.scales:
        height, width = SIZE[0] * scale, SIZE[1] * scale
        tokens = f"{height // PATCH}x{width // PATCH}"
        print(f"\n{height}x{width}, {PATCH}-pixel patches ({tokens} tokens per frame)")
        print("| frame offset | rotation (px) | translation (px) | p90 (px) | translation (patches) |")
        print("|---|---|---|---|---|")
        for k, row in measure(scale).items():
            print(
                f"| {k} | {row['rotation_px']:.2f} | {row['translation_px']:.2f} | "
                f"{row['translation_p90_px']:.2f} | {row['translation_patches']:.3f} |"
            )
    if probe is not None:
        step, flow, prior = probe
        print(
            f"\nflow probe on the committed pre-training state (step {step}): held-out L1 {flow:.3f} "
            f"patches = {flow * PATCH:.1f} px at {SIZE[0]}x{SIZE[1]} "
            f"(position prior {prior:.3f} = {prior * PATCH:.1f} px)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
