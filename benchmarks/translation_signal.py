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

``--readout STEPS`` asks whether that error is the aggregator's or its read-out's: on the committed
state, frozen, a fresh linear probe and a two-hidden-layer MLP probe are trained side by side on
the same batches of the pre-training's own windows and scored on its held-out learning-curve
windows next to the committed linear probe.

    python benchmarks/translation_signal.py                  # about 40 s
    python benchmarks/translation_signal.py --readout 3000   # + about 10 minutes on 1 thread
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import statistics
import sys
import time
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
STATE = CURVE.with_name("state.pt")
PRETRAIN_SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "make_demo_checkpoint.py"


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


def pretrain_module():
    """``scripts/make_demo_checkpoint.py`` as a module (registered, as its dataclasses need)."""
    if "make_demo_checkpoint" in sys.modules:
        return sys.modules["make_demo_checkpoint"]
    spec = importlib.util.spec_from_file_location("make_demo_checkpoint", PRETRAIN_SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def readout_probe(
    steps: int,
    state: Path = STATE,
    sequences: int = 8,
    batch: int = 8,
    report_every: int = 500,
    seed: int = 1,
    frames: int = 60,
) -> list[dict[str, float]]:
    """Held-out flow L1 (patches) of a fresh linear and a fresh MLP probe trained ``steps`` steps on the
    frozen aggregator of ``state``, with the committed probe's; one row per ``report_every`` steps."""
    pretrain = pretrain_module()
    saved = torch.load(state, map_location="cpu", weights_only=True)
    settings = pretrain.Settings(**saved["settings"])
    model = pretrain.build_vggt(pretrain.stand_in_config(settings))
    model.load_state_dict(saved["model"])
    model.eval().requires_grad_(False)
    committed = pretrain.FlowProbe(model)  # its hook keeps the last layer's tokens of every pass
    committed.load_state_dict(saved["flow_probe"])
    dim = 2 * settings.width
    probes = {
        "linear": torch.nn.Linear(dim, 2),
        "mlp": torch.nn.Sequential(
            torch.nn.Linear(dim, 256), torch.nn.GELU(), torch.nn.Linear(256, 256), torch.nn.GELU(),
            torch.nn.Linear(256, 2),
        ),
    }  # fmt: skip
    optimizer = torch.optim.AdamW([p for probe in probes.values() for p in probe.parameters()], lr=1e-3)
    data = pretrain.render_training_set(sequences, frames, seed=100 + settings.seed)
    curve = pretrain.LearningCurve(frames, settings.patch)
    generator = torch.Generator().manual_seed(seed)
    first = model.aggregator.patch_start_idx

    def predict(images: torch.Tensor) -> dict[str, torch.Tensor]:
        with torch.no_grad():
            model.aggregator(images, [-1])
        tokens = committed.tokens[:, :, first:].float()
        shape = (*tokens.shape[:2], images.shape[-2] // settings.patch, -1, 2)
        heads = {"committed": committed.linear, **probes}
        return {name: head(tokens).reshape(shape) for name, head in heads.items()}

    def score() -> dict[str, float]:
        predicted: dict[str, list[torch.Tensor]] = {}
        with torch.no_grad():
            for j in range(0, len(curve.windows), 8):
                images = torch.stack([w["images"] for w in curve.windows[j : j + 8]])
                for name, flow in predict(images).items():
                    predicted.setdefault(name, []).extend(flow)
        return {name: curve.flow_l1(flows) for name, flows in predicted.items()}

    rows = []
    start = time.time()
    for step in range(1, steps + 1):
        window = pretrain.sample_window_length(settings, generator)
        # the probe's data is rendered without the margin that turned cameras need: no rotation jitter
        sample = pretrain.sample_batch(
            data, batch, window, generator, settings.max_step, 0.0, with_points=True, patch=settings.patch
        )
        valid = sample["flow_valid"][:, 1:]
        predicted = predict(sample["images"])
        loss = sum((predicted[name] - sample["flow"]).abs().sum(-1)[:, 1:][valid].mean() for name in probes)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if step % report_every == 0 or step == steps:
            rows.append({"step": step, "seconds": time.time() - start, **score(), "zero": curve.zero_flow_l1})
            print("readout " + "  ".join(f"{k} {v:.4f}" for k, v in rows[-1].items()), flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scales", type=int, nargs="+", default=[1, 2], help="multiples of 56x168")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--readout", type=int, default=0, metavar="STEPS", help="also the read-out probe")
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
    if args.readout:
        readout_probe(args.readout)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
