"""Build ``assets/demo-clear.safetensors``: a small VGGT pre-trained *supervised* on clear streets.

This is the stand-in for VGGT's supervised pre-training: a VGGT-shaped network (camera and depth
heads; a point head during training) learns VGGT's outputs from the exact ground truth of ``clear``
synthetic sequences — the 9-number pose encoding, exp-activated depth with an ``expp1``
confidence and, as VGGT is also trained, dense point maps in frame 0's camera — in VGGT's
normalised scale (a window's ground truth is expressed in frame 0's camera and divided by the
window's mean valid depth). ``recipes/demo.yaml`` then adapts it, self-supervised, to another preset.

Training data covers the motion a driving camera sees: every route of the renderer but the loop
(gentle curves both ways, 90-degree junction turns, hills with pitch and roll from bumps), speed
changes and stops, several focal lengths and principal points; windows of ``--min-window`` to
``--max-window`` frames with frame steps 1 to ``--max-step``.

Losses (VGGT's recipe in spirit): L1 on every camera-head iteration (later iterations weigh more)
with the quaternion slots weighted up (``--rotation-weight``: a degree of rotation moves a quaternion
slot by only 0.009); the translation of frames 1.. once more, divided by the window's mean step
length (``--path-weight``), because a window's steps are a few hundredths of its mean depth and
unweighted L1 leaves them to noise (the network then predicts one translation for every frame);
the confidence-weighted depth error ``C·|d - d*| - alpha·log C``; and the same form on the frame-0
point maps of the point head (``--point-weight``), a dense cross-frame target: every pixel of
frame i must be placed in frame 0's camera. The point head is dropped from the written file.

The learning curve (``--eval-every`` steps) is read on held-out windows (seeds never trained on):
translation L1 against the best constant translation, the rank correlation of predicted and true
distances from frame 0 inside each window, and per-window camera-centre and rotation errors as
ratios to constant velocity (Sim(3)-fitted per window) and to no rotation.

Training is resumable: ``--state DIR`` saves the network, the optimiser and the random streams every
``--save-minutes`` and at the end of a sitting (``--minutes``); ``--resume`` continues exactly where
it stopped (same settings, read from the state). ``--steps`` fixes the schedule (warm-up, cosine);
given with ``--resume`` it re-targets the saved one (the cosine continues towards the new end).
When the last step is done the script scores the network (VGGT reading) and constant velocity on
held-out turning streets and writes ``--out``.

``--device cuda --precision bf16`` trains on a GPU (bf16 autocast, larger ``--batch``).

Usage::

    python scripts/make_demo_checkpoint.py --steps 20000 --state runs/pretrain --minutes 60
    python scripts/make_demo_checkpoint.py --state runs/pretrain --resume --minutes 60
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from gpa_adapt.backbone import VGGTConfig, build_vggt, extri_intri_to_pose_encoding
from gpa_adapt.backbone.loading import save_backbone
from gpa_adapt.backbone.pose_encoding import pose_encoding_to_extri_intri
from gpa_adapt.baselines import constant_velocity
from gpa_adapt.geometry import (
    backproject,
    pixel_grid,
    project,
    rotation_angle,
    se3_inverse,
    so3_exp,
    w2c_to_window_poses,
)
from gpa_adapt.metrics import window_pose_errors
from gpa_adapt.synth import render_sequence, rotated_views

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "src" / "gpa_adapt" / "assets" / "demo-clear.safetensors"
SIZE = (56, 168)
ROUTES = ("curves", "junctions", "hills", "mixed")
HELD_OUT = (
    "synth:clear?route=junctions&frames=60&seed={seed}&size=56x168&stops=0",
    "synth:clear?route=curves&frames=60&seed={seed}&size=56x168&stops=0",
)
HELD_OUT_SEEDS = (9001, 9002)  # training renders use seeds 100 + i, far from these
CURVE_SEEDS = (9101, 9102, 9103, 9104)  # learning-curve windows, never trained on
CURVE_WINDOW = 6
MARGIN = (8, 24)  # rows, columns rendered around SIZE for rotation jitter (same 1:3 aspect)
JITTER_DEG = (1.5, 6.0, 1.5)  # largest pitch (x), yaw (y), roll (z) turn of a jittered frame
POINT_MAX_DEPTH = 80.0  # metres: farther pixels (distant facades) are left out of the point loss
MAX_PACKAGED_BYTES = 25_000_000
MIN_STEP = 0.01  # path-loss floor (normalised units; a moving window's step is about 0.03)


@dataclass
class Settings:
    """Everything that defines a pre-training run; saved with the state so that a resume matches."""

    steps: int = 20000
    seed: int = 0
    sequences: int = 24
    frames: int = 60
    batch: int = 4
    lr: float = 5e-4
    width: int = 48
    depth: int = 6
    heads: int = 3
    patch: int = 14
    layer_scale: float = 0.01
    rotation_weight: float = 10.0
    translation_weight: float = 1.0
    path_weight: float = 0.0
    point_weight: float = 0.0
    flow_weight: float = 0.0
    flow_warmup: int = 0
    min_window: int = 3
    max_window: int = 6
    max_step: int = 3
    rotation_jitter: float = 0.0
    color_jitter: float = 0.0  # fraction of windows with one photometric change for all their frames
    device: str = "cpu"
    precision: str = "fp32"
    schedule_minutes: float = 0.0  # > 0: warm-up and cosine over this much wall clock, not ``steps``


PROFILES: dict[str, dict[str, Any]] = {
    # One H100 in at most 6 minutes (benchmarks/gpu_pretrain.sh): a 4x wider, deeper stand-in,
    # 4x the training streets, 8x the batch, bf16 autocast, a wall-clock schedule.
    "gpu": {
        "device": "cuda",
        "precision": "bf16",
        "width": 128,
        "depth": 8,
        "heads": 4,
        "batch": 32,
        "sequences": 96,
        "lr": 4e-4,
        "steps": 6000,
        "schedule_minutes": 5.0,
        "flow_weight": 1.0,
        "path_weight": 1.0,
        "flow_warmup": 1500,
        "layer_scale": 1.0,
        "min_window": 2,
        "max_window": 6,
    },
}
"""Named settings (``--profile``); explicit flags still override them."""


def stand_in_config(settings: Settings) -> VGGTConfig:
    """The stand-in's VGGT config: the tiny preset at ``width`` x ``depth`` (and ``patch``), camera
    and depth heads, plus the point head when the point loss is on."""
    tiny = VGGTConfig.preset("tiny")
    heads = ["camera", "depth"] + (["point"] if settings.point_weight > 0 else [])
    width, depth, patch = settings.width, settings.depth, settings.patch
    taps = tuple(sorted({max(depth // 6, 1), depth // 3, (2 * depth) // 3, depth - 1}))
    if len(taps) != 4:
        taps = (1, 2, depth - 2, depth - 1)
    dino = dataclasses.replace(
        tiny.aggregator.patch_embed, embed_dim=width, num_heads=settings.heads, patch_size=patch
    )
    aggregator = dataclasses.replace(
        tiny.aggregator, embed_dim=width, depth=depth, num_heads=settings.heads, patch_size=patch,
        init_values=settings.layer_scale, patch_embed=dino,
    )  # fmt: skip

    def dpt(head):
        return dataclasses.replace(head, dim_in=2 * width, patch_size=patch, intermediate_layer_idx=taps)

    config = dataclasses.replace(
        tiny,
        embed_dim=width,
        patch_size=patch,
        aggregator=aggregator,
        camera_head=dataclasses.replace(tiny.camera_head, dim_in=2 * width),
        depth_head=dpt(tiny.depth_head),
        point_head=dpt(tiny.point_head),
    )
    return config.with_heads(heads)


def render_training_sequence(index: int, frames: int, seed: int, margin: bool = False):
    """The ``index``-th training sequence (see :func:`render_training_set`)."""
    size = (SIZE[0] + 2 * MARGIN[0], SIZE[1] + 2 * MARGIN[1]) if margin else SIZE
    g = torch.Generator().manual_seed(seed + index)
    u = torch.rand(4, generator=g).tolist()
    return render_sequence(
        "clear",
        frames,
        size=size,
        seed=seed + index,
        route=ROUTES[index % len(ROUTES)],
        stops=int(index % 3 == 0),
        focal_scale=(0.8 + 0.5 * u[0]) * (SIZE[1] / size[1] if margin else 1.0),
        principal_dx=0.06 * (u[1] - 0.5),
        principal_dy=0.06 * (u[2] - 0.5),
        speed_change=0.5 * u[3],
    )


def render_training_set(count: int, frames: int, seed: int, margin: bool = False, workers: int = 1) -> list:
    """``count`` clear sequences of ``frames`` frames at :data:`SIZE` (plus :data:`MARGIN` on each
    side when ``margin``, with the focal length of the unmargined frame), cycling through the routes
    with random focal scale, principal point, stops and speed changes; rendered by ``workers``
    processes (the same sequences whatever the count)."""
    if workers <= 1:
        return [render_training_sequence(i, frames, seed, margin) for i in range(count)]
    from concurrent.futures import ProcessPoolExecutor
    from functools import partial
    from multiprocessing import get_context

    job = partial(render_training_sequence, frames=frames, seed=seed, margin=margin)
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
        return list(pool.map(job, range(count)))


COLOR_JITTER = {"brightness": (0.35, 1.3), "contrast": (0.5, 1.3), "gain": (0.85, 1.15)}
"""Ranges of :func:`jitter_colors`: brightness and contrast factors, per-channel gain."""


def jitter_colors(frames: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """One random photometric change for every frame of a window ``(S, 3, H, W)`` in [0, 1]: a
    brightness factor, a contrast factor about the window's mean and a per-channel gain, drawn from
    :data:`COLOR_JITTER`. The same change for all frames keeps them photometrically consistent, so
    the network sees darker, flatter or tinted streets (dusk, snow) without their geometry changing."""

    def uniform(low: float, high: float, *shape: int) -> torch.Tensor:
        return low + (high - low) * torch.rand(*shape, generator=generator)

    brightness = uniform(*COLOR_JITTER["brightness"], 1)
    contrast = uniform(*COLOR_JITTER["contrast"], 1)
    gain = uniform(*COLOR_JITTER["gain"], 3).view(1, 3, 1, 1)
    mean = frames.mean()
    return ((frames - mean) * contrast + mean).mul(brightness * gain).clamp(0.0, 1.0)


def _jitter_rotations(frames: int, generator: torch.Generator) -> torch.Tensor:
    """``(frames, 3, 3)`` independent turns, uniform within :data:`JITTER_DEG` per axis."""
    limit = torch.deg2rad(torch.tensor(JITTER_DEG, dtype=torch.float64))
    return so3_exp((2 * torch.rand(frames, 3, generator=generator, dtype=torch.float64) - 1) * limit)


def window_targets(
    frames: torch.Tensor,
    depth: torch.Tensor,
    poses: torch.Tensor,
    K: torch.Tensor,
    with_points: bool,
    patch: int = 0,
) -> dict[str, torch.Tensor]:
    """VGGT-normalised ground truth of one window: poses relative to frame 0, translations and depth
    divided by the mean valid depth. ``pose_enc (S, 9)``, ``depth (S, H, W)`` (0 = invalid), with
    ``with_points`` ``points (S, H, W, 3)`` in frame 0's camera and ``point_valid (S, H, W)``, and
    with a ``patch`` size also :func:`patch_flow`'s ``flow`` and ``flow_valid``."""
    window = len(frames)
    poses = se3_inverse(poses[:1].double()) @ poses.double()
    depth = depth.double()
    valid = depth > 0
    scale = depth[valid].mean()
    poses[:, :3, 3] /= scale
    w2c = se3_inverse(poses)
    out = {
        "images": frames.float(),
        "pose_enc": extri_intri_to_pose_encoding(w2c, K.double().expand(window, 3, 3), SIZE).float(),
        "depth": (depth / scale).float(),
    }
    if with_points:
        camera_points = backproject(depth / scale, K.double())
        rotated = torch.einsum("sij,shwj->shwi", poses[:, :3, :3], camera_points)
        frame0 = rotated + poses[:, None, None, :3, 3]
        out["points"] = frame0.float()
        out["point_valid"] = valid & (depth < POINT_MAX_DEPTH)
        if patch:
            out["flow"], out["flow_valid"] = patch_flow(frame0, valid, K.double(), patch)
    return out


def patch_flow(
    frame0_points: torch.Tensor, valid: torch.Tensor, K: torch.Tensor, patch: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each patch of each frame lands in frame 0, in patches: ``(S, h, w, 2)`` mean
    displacement ``(du, dv) / patch`` of the patch's pixels and ``(S, h, w)`` validity (at least
    half of its pixels have depth and land inside frame 0's image, in front of its camera).

    A dense cross-frame target (the tracks VGGT is also trained on) that costs one linear layer
    on the aggregator's patch tokens.
    """
    height, width = valid.shape[-2:]
    uv, z = project(frame0_points, K)
    pixels = pixel_grid(height, width, dtype=uv.dtype)
    inside = (
        (uv[..., 0] > -0.5) & (uv[..., 0] < width - 0.5) & (uv[..., 1] > -0.5) & (uv[..., 1] < height - 0.5)
    )
    ok = (valid & (z > 1e-6) & inside).to(uv.dtype)
    moved = (uv - pixels) * ok[..., None]

    def pooled(x: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.avg_pool2d(x, patch)

    count = pooled(ok[:, None])[:, 0]
    mean = pooled(moved.permute(0, 3, 1, 2)).permute(0, 2, 3, 1) / count.clamp_min(1e-6)[..., None]
    return (mean / patch).float(), count >= 0.5


def sample_window_length(settings: Settings, generator: torch.Generator) -> int:
    """One training window's frame count, uniform in ``[min_window, max_window]``."""
    return int(torch.randint(settings.min_window, settings.max_window + 1, (1,), generator=generator))


def sample_batch(
    sequences: list,
    batch: int,
    window: int,
    generator: torch.Generator,
    max_step: int = 3,
    rotation_jitter: float = 0.0,
    with_points: bool = False,
    patch: int = 0,
    color_jitter: float = 0.0,
) -> dict[str, torch.Tensor]:
    """Random windows (frame step 1 to ``max_step``) with VGGT-normalised ground truth.

    With ``rotation_jitter > 0`` the sequences must carry :data:`MARGIN`; that fraction of the
    windows is seen through turned cameras, the rest through the plain centre crop. With
    ``color_jitter > 0`` that fraction of the windows gets :func:`jitter_colors` (targets unchanged).

    Returns ``images (B, S, 3, H, W)``, ``pose_enc (B, S, 9)``, ``depth (B, S, H, W)`` (0 = invalid)
    and, ``with_points``, ``points (B, S, H, W, 3)`` and ``point_valid (B, S, H, W)`` (with a
    ``patch`` size also ``flow (B, S, h, w, 2)`` and ``flow_valid``).
    """
    items = []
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
        if color_jitter > 0 and float(torch.rand(1, generator=generator)) < color_jitter:
            frames = jitter_colors(frames, generator)
        items.append(window_targets(frames, depth, poses, K, with_points, patch))
    return {key: torch.stack([item[key] for item in items]) for key in items[0]}


def path_lengths(pose_enc: torch.Tensor, floor: float = MIN_STEP) -> torch.Tensor:
    """Mean step length between consecutive camera centres of each window ``(B,)`` (encoding units),
    at least ``floor``: a window of a stopped car has no path to divide by."""
    centres = encoding_poses(pose_enc)[..., :3, 3]
    return (centres[:, 1:] - centres[:, :-1]).norm(dim=-1).mean(1).clamp_min(floor)


def encoding_poses(pose_enc: torch.Tensor) -> torch.Tensor:
    """``(B, S, 9)`` encodings -> camera-to-world ``(B, S, 4, 4)`` relative to frame 0 (float64)."""
    extrinsics, _ = pose_encoding_to_extri_intri(pose_enc.detach().double(), SIZE)
    row = torch.zeros(*extrinsics.shape[:-2], 1, 4, dtype=extrinsics.dtype, device=extrinsics.device)
    row[..., 0, 3] = 1.0
    return w2c_to_window_poses(torch.cat([extrinsics, row], dim=-2))


def confident_error(
    error: torch.Tensor, conf: torch.Tensor, valid: torch.Tensor, alpha: float
) -> torch.Tensor:
    """VGGT's aleatoric form ``mean_valid(C·e - alpha·log C)``."""
    return (conf * error - alpha * torch.log(conf))[valid].mean()


class FlowProbe(torch.nn.Module):
    """A linear layer on the last aggregator layer's patch tokens predicting :func:`patch_flow`.

    It reads the tokens through a forward hook on ``model.aggregator`` (no second pass) and is not
    part of the packaged network.
    """

    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.linear = torch.nn.Linear(2 * model.config.aggregator.embed_dim, 2)
        self.patch = model.config.aggregator.patch_size
        self.tokens: torch.Tensor | None = None
        self.start = model.aggregator.patch_start_idx
        model.aggregator.register_forward_hook(self._keep)

    def _keep(self, module, inputs, output) -> None:
        self.tokens = output[0][-1]

    def forward(self, image_hw: tuple[int, int]) -> torch.Tensor:
        """``(B, S, h, w, 2)`` predicted displacement to frame 0, in patches."""
        tokens = self.tokens[:, :, self.start :]
        batch, frames = tokens.shape[:2]
        return self.linear(tokens.float()).reshape(batch, frames, image_hw[0] // self.patch, -1, 2)


def flow_loss(model: torch.nn.Module, flow_probe: FlowProbe, batch: dict[str, torch.Tensor]):
    """The warm-up stage (``--flow-warmup``): the aggregator and the flow probe alone learn where
    each patch lands in frame 0 (no heads run, so a step costs a fraction of a full one)."""
    model.aggregator(batch["images"], [-1])
    predicted = flow_probe(tuple(batch["images"].shape[-2:]))
    flow = (predicted - batch["flow"]).abs().sum(-1)[:, 1:][batch["flow_valid"][:, 1:]].mean()
    return flow, {"flow": float(flow.detach())}


def pretrain_loss(
    model: torch.nn.Module,
    batch: dict[str, torch.Tensor],
    settings: Settings,
    alpha: float = 0.2,
    flow_probe: FlowProbe | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The supervised loss of a batch; returns ``(total, {camera, path, depth, point, flow})``."""
    out = model(batch["images"])
    target = batch["pose_enc"]
    slot_weight = torch.ones(target.shape[-1], device=target.device)
    slot_weight[0:3] = settings.translation_weight
    slot_weight[3:7] = settings.rotation_weight
    iterations = out["pose_enc_list"]
    weights = [0.6 ** (len(iterations) - 1 - i) for i in range(len(iterations))]
    camera = sum(w * ((p.float() - target).abs() * slot_weight).mean() for w, p in zip(weights, iterations))
    camera = camera / sum(weights)
    total = 5.0 * camera
    parts = {"camera": float(camera.detach())}
    if settings.path_weight > 0:
        step = path_lengths(target).float()
        relative = [
            ((p[:, 1:, :3].float() - target[:, 1:, :3]).abs().sum(-1).mean(1) / step).mean()
            for p in iterations
        ]
        path = sum(w * r for w, r in zip(weights, relative)) / sum(weights)
        total = total + settings.path_weight * path
        parts["path"] = float(path.detach())
    valid = batch["depth"] > 0
    depth = confident_error(
        (out["depth"][..., 0].float() - batch["depth"]).abs(), out["depth_conf"].float(), valid, alpha
    )
    total = total + depth
    parts["depth"] = float(depth.detach())
    if settings.point_weight > 0:
        error = (out["world_points"].float() - batch["points"]).norm(dim=-1)
        point = confident_error(error, out["world_points_conf"].float(), batch["point_valid"], alpha)
        total = total + settings.point_weight * point
        parts["point"] = float(point.detach())
    if flow_probe is not None and settings.flow_weight > 0:
        predicted = flow_probe(tuple(batch["images"].shape[-2:]))
        flow = (predicted - batch["flow"]).abs().sum(-1)[:, 1:][batch["flow_valid"][:, 1:]].mean()
        total = total + settings.flow_weight * flow
        parts["flow"] = float(flow.detach())
    return total, parts


def _rank(x: torch.Tensor) -> torch.Tensor:
    return x.argsort().argsort().double()


def spearman(a: torch.Tensor, b: torch.Tensor) -> float:
    """Rank correlation of two 1-D tensors (0 when either is constant)."""
    ra, rb = _rank(a), _rank(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    denominator = float(ra.norm() * rb.norm())
    return float((ra * rb).sum()) / denominator if denominator > 0 else 0.0


class LearningCurve:
    """Held-out windows (:data:`CURVE_SEEDS`, every 3rd start) and the in-window geometry metrics."""

    def __init__(self, frames: int = 60, patch: int = 14) -> None:
        self.windows: list[dict[str, torch.Tensor]] = []
        for i, seed in enumerate(CURVE_SEEDS):
            route = ("junctions", "curves")[i % 2]
            seq = render_sequence("clear", frames, size=SIZE, seed=seed, route=route, stops=0)
            for start in range(0, frames - CURVE_WINDOW + 1, 3):
                idx = torch.arange(start, start + CURVE_WINDOW)
                item = window_targets(seq.images[idx], seq.depth[idx], seq.gt_poses[idx], seq.K, True, patch)
                del item["points"], item["point_valid"]
                item["truth"] = se3_inverse(seq.gt_poses[idx[:1]].double()) @ seq.gt_poses[idx].double()
                self.windows.append(item)
        translations = torch.stack([w["pose_enc"][1:, :3] for w in self.windows])
        self.constant = translations.reshape(-1, 3).median(0).values
        self.constant_l1 = float((translations - self.constant).abs().mean())
        self.zero_flow_l1 = self.flow_l1([torch.zeros_like(w["flow"]) for w in self.windows])
        flows = torch.stack([w["flow"] for w in self.windows])
        prior = flows.median(0).values  # per frame of the window and patch: the flow position alone gives
        self.prior_flow_l1 = self.flow_l1([prior] * len(self.windows))

    def flow_l1(self, predicted: list[torch.Tensor]) -> float:
        """Mean patch-flow L1 of ``predicted`` (one ``(S, h, w, 2)`` per held-out window) over
        frames 1.. and valid patches, in patches."""
        errors = [
            (p - w["flow"]).abs().sum(-1)[1:][w["flow_valid"][1:]] for p, w in zip(predicted, self.windows)
        ]
        return float(torch.cat(errors).mean())

    @torch.no_grad()
    def measure(
        self, model: torch.nn.Module, device: str = "cpu", flow_probe: FlowProbe | None = None
    ) -> dict[str, float]:
        """``t_l1`` (vs ``t_l1_constant``), ``order_rho``, ``centre_ratio``, ``rotation_ratio`` and,
        with the flow probe, ``flow_l1`` (vs ``flow_l1_zero`` and ``flow_l1_prior``, the median
        flow of each patch of each frame over the windows; in patches)."""
        was_training = model.training
        model.eval()
        rows: dict[str, list[float]] = {k: [] for k in ("t_l1", "rho", "centre", "cv", "rot", "rot0")}
        flows = []
        for j in range(0, len(self.windows), 8):
            chunk = self.windows[j : j + 8]
            images = torch.stack([w["images"] for w in chunk]).to(device)
            encodings = model(images)["pose_enc"].float().cpu()
            if flow_probe is not None:
                flows.extend(flow_probe(tuple(images.shape[-2:])).float().cpu())
            for w, encoding, poses in zip(chunk, encodings, encoding_poses(encodings)):
                truth = w["truth"]
                rows["t_l1"].append(float((encoding[1:, :3] - w["pose_enc"][1:, :3]).abs().mean()))
                rows["rho"].append(spearman(poses[1:, :3, 3].norm(dim=-1), truth[1:, :3, 3].norm(dim=-1)))
                centre, rot = window_pose_errors(poses, truth)
                rows["centre"].append(centre)
                rows["rot"].append(rot)
                rows["cv"].append(
                    window_pose_errors(torch.from_numpy(constant_velocity(len(truth))), truth)[0]
                )
                rows["rot0"].append(float(torch.rad2deg(rotation_angle(truth[1:, :3, :3])).mean()))
        model.train(was_training)
        mean = {k: statistics.mean(v) for k, v in rows.items()}
        measured = {
            "t_l1": mean["t_l1"],
            "t_l1_constant": self.constant_l1,
            "order_rho": mean["rho"],
            "centre_ratio": mean["centre"] / mean["cv"],
            "rotation_ratio": mean["rot"] / mean["rot0"],
        }
        if flow_probe is not None:
            measured.update(
                flow_l1=self.flow_l1(flows), flow_l1_zero=self.zero_flow_l1, flow_l1_prior=self.prior_flow_l1
            )
        return measured


def learning_rate_factor(step: int, steps: int, warmup: int = 200) -> float:
    """Linear warm-up, then cosine to 2 % over the schedule of ``steps``."""
    progress = min(step / max(steps, 1), 1.0)
    return min(1.0, (step + 1) / warmup) * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * progress)))


class ResumeError(ValueError):
    """A resumed run asked for something its saved state cannot give (shown without a traceback)."""


class TrainState:
    """Network, optimiser, step and random streams of a run, saved atomically to ``DIR/state.pt``.

    The file holds tensors and plain containers only, so it loads with ``weights_only=True``.
    """

    def __init__(self, directory: Path | None) -> None:
        self.directory = directory
        self.path = directory / "state.pt" if directory else None

    def save(
        self, model, optimizer, step: int, generator: torch.Generator, settings: Settings, flow_probe=None
    ) -> None:
        if self.path is None:
            return
        self.directory.mkdir(parents=True, exist_ok=True)
        payload = {
            "settings": dataclasses.asdict(settings),
            "step": step,
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "flow_probe": flow_probe.state_dict() if flow_probe is not None else {},
            "generator": generator.get_state(),
            "torch_rng": torch.get_rng_state(),
        }
        temporary = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        torch.save(payload, temporary)
        os.replace(temporary, self.path)

    def load(self) -> dict[str, Any]:
        if self.path is None or not self.path.is_file():
            raise ResumeError(f"--resume: no saved state at {self.path}")
        return torch.load(self.path, map_location="cpu", weights_only=True)


def train(
    settings: Settings,
    state_dir: Path | None = None,
    resume: bool = False,
    minutes: float | None = None,
    eval_every: int = 500,
    log_every: int = 100,
    save_minutes: float = 5.0,
    curve_frames: int = 60,
    sitting_steps: int | None = None,
    render_workers: int = 1,
    schedule_steps: int | None = None,
    sequences: int | None = None,
    color_jitter: float | None = None,
) -> tuple[torch.nn.Module, bool]:
    """Pre-train (or continue) for this sitting (``minutes`` of wall clock or ``sitting_steps``
    steps, whichever ends first); returns ``(model in eval mode, schedule finished)``.

    ``schedule_steps`` on a resumed run re-targets its schedule (the cosine continues from the
    current step towards the new end), e.g. to finish a long CPU run sooner. ``sequences`` on a
    resumed run changes how many training streets are rendered (the first ones are the same
    streets as before): the network and optimiser continue on a larger (or smaller) set;
    ``color_jitter`` on a resumed run changes the fraction of photometrically jittered windows."""
    state = TrainState(state_dir)
    saved = state.load() if resume else None
    if saved is not None:
        settings = Settings(**saved["settings"])
        if schedule_steps is not None:
            if schedule_steps <= int(saved["step"]):
                raise ResumeError(
                    f"--steps {schedule_steps}: the run in {state.path} is already at step "
                    f"{saved['step']}; a resumed schedule must end later than that"
                )
            settings = dataclasses.replace(settings, steps=schedule_steps)
        changes = {
            "sequences": ("training streets", sequences),
            "color_jitter": ("colour-jittered windows", color_jitter),
        }
        for name, (label, value) in changes.items():
            if value is not None and value != getattr(settings, name):
                print(f"{label}: {getattr(settings, name)} -> {value}", flush=True)
                settings = dataclasses.replace(settings, **{name: value})
    device = torch.device(settings.device)
    torch.manual_seed(settings.seed)
    generator = torch.Generator().manual_seed(settings.seed)
    t0 = time.time()
    data = render_training_set(
        settings.sequences,
        settings.frames,
        seed=100 + settings.seed,
        margin=settings.rotation_jitter > 0,
        workers=render_workers,
    )
    curve = LearningCurve(curve_frames, settings.patch)
    print(f"rendered {settings.sequences} x {settings.frames} frames in {time.time() - t0:.0f} s", flush=True)
    model = build_vggt(stand_in_config(settings)).to(device)
    flow_probe = FlowProbe(model).to(device) if settings.flow_weight > 0 else None
    trained = list(model.parameters()) + (list(flow_probe.parameters()) if flow_probe else [])
    optimizer = torch.optim.AdamW(trained, lr=settings.lr, weight_decay=0.01)
    step = 0
    if saved is not None:
        model.load_state_dict(saved["model"])
        if flow_probe is not None:
            flow_probe.load_state_dict(saved["flow_probe"])
        optimizer.load_state_dict(saved["optimizer"])
        generator.set_state(saved["generator"])
        torch.set_rng_state(saved["torch_rng"])
        step = int(saved["step"])
        print(f"resumed from {state.path} at step {step} of {settings.steps}", flush=True)
    parameters = sum(p.numel() for p in model.parameters())
    print(f"network: {parameters:,} parameters ({json.dumps(dataclasses.asdict(settings))})", flush=True)
    model.train()
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=settings.precision == "bf16")
    start = last_save = time.time()
    budget = (minutes or 0.0) * 60.0
    curve_path = state_dir / "curve.csv" if state_dir else None
    with_points = settings.point_weight > 0 or settings.flow_weight > 0
    patch = settings.patch if settings.flow_weight > 0 else 0
    last_step = min(settings.steps, step + sitting_steps) if sitting_steps else settings.steps
    timed = settings.schedule_minutes * 60.0
    if timed:
        last_step = sitting_steps or 10**9
    while step < last_step and not (budget and time.time() - start >= budget):
        if timed and time.time() - start >= timed:
            break
        progress_steps = (time.time() - start) / timed * settings.steps if timed else step
        for group in optimizer.param_groups:
            group["lr"] = settings.lr * learning_rate_factor(int(progress_steps), settings.steps)
        window = sample_window_length(settings, generator)
        batch = sample_batch(
            data, settings.batch, window, generator, settings.max_step, settings.rotation_jitter, with_points,
            patch, settings.color_jitter,
        )  # fmt: skip
        batch = {key: value.to(device) for key, value in batch.items()}
        with autocast:
            if step < settings.flow_warmup:
                total, parts = flow_loss(model, flow_probe, batch)
            else:
                total, parts = pretrain_loss(model, batch, settings, flow_probe=flow_probe)
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(trained, 1.0)
        optimizer.step()
        if step % log_every == 0:
            losses = "  ".join(f"{k} {v:.4f}" for k, v in parts.items())
            print(f"step {step:6d}  {time.time() - start:6.0f} s  {losses}", flush=True)
        if step % eval_every == 0 or step == settings.steps - 1:
            with autocast:
                measured = curve.measure(model, settings.device, flow_probe)
            print(
                "curve " + json.dumps({"step": step, **{k: round(v, 4) for k, v in measured.items()}}),
                flush=True,
            )
            if curve_path is not None:
                curve_path.parent.mkdir(parents=True, exist_ok=True)
                header = not curve_path.exists()
                with curve_path.open("a") as handle:
                    if header:
                        handle.write("step," + ",".join(measured) + "\n")
                    handle.write(f"{step}," + ",".join(f"{v:.6f}" for v in measured.values()) + "\n")
        step += 1
        if time.time() - last_save >= save_minutes * 60.0:
            state.save(model, optimizer, step, generator, settings, flow_probe)
            last_save = time.time()
    state.save(model, optimizer, step, generator, settings, flow_probe)
    finished = step >= settings.steps or bool(timed and time.time() - start >= timed)
    print(f"step {step} of {settings.steps} after {time.time() - start:.0f} s this sitting", flush=True)
    return model.eval(), finished


def score_held_out(model: torch.nn.Module) -> dict[str, float]:
    """ATE RMSE (m, Sim(3)) of the network (VGGT reading, the demo's eval windows) and of constant
    velocity, pooled over the held-out turning sequences."""
    from gpa_adapt.adapt import GPAModule
    from gpa_adapt.adapt.evaluate import evaluate_baselines, evaluate_model
    from gpa_adapt.recipe import load_recipe

    specs = [spec.format(seed=s) for spec in HELD_OUT for s in HELD_OUT_SEEDS]
    recipe = load_recipe("bench", ["heads.mode=vggt", "eval.plot=false"])
    module = GPAModule(recipe, model=model.cpu())
    network = evaluate_model(module, specs, recipe.eval)
    baselines, _ = evaluate_baselines(specs, ["constant_velocity"], recipe.eval.align)
    return {"network": network["ate_rmse"], "constant_velocity": baselines["constant_velocity"]["ate_rmse"]}


def packaged_network(model: torch.nn.Module) -> torch.nn.Module:
    """The network as packaged: camera and depth heads only (the point head served pre-training)."""
    config = model.config.with_heads(["camera", "depth"])
    packaged = build_vggt(config)
    packaged.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("point_head.")})
    return packaged.eval()


def write_checkpoint(model: torch.nn.Module, out: Path) -> int:
    """Write the packaged network, in float16 when float32 would exceed :data:`MAX_PACKAGED_BYTES`."""
    packaged = packaged_network(model)
    nbytes = sum(t.numel() * t.element_size() for t in packaged.state_dict().values())
    dtype = torch.float16 if nbytes > MAX_PACKAGED_BYTES else None
    out.parent.mkdir(parents=True, exist_ok=True)
    return save_backbone(packaged, out, dtype=dtype)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    defaults = Settings()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add = parser.add_argument
    add(
        "--steps",
        type=int,
        help=f"schedule length (default {defaults.steps}; with --resume it re-targets the saved schedule)",
    )
    add("--minutes", type=float, help="stop this sitting after this many minutes (state is saved)")
    add("--state", type=Path, help="folder for the resumable state and the learning curve")
    add("--resume", action="store_true", help="continue the run saved in --state")
    add("--save-minutes", type=float, default=5.0, help="save the state this often (default 5)")
    add("--eval-every", type=int, default=500, help="learning-curve row every N steps (default 500)")
    add(
        "--sequences",
        type=int,
        help=f"clear sequences to render (default {defaults.sequences}; with --resume: more or fewer)",
    )
    add("--frames", type=int, default=defaults.frames, help="frames per sequence")
    add("--batch", type=int, default=defaults.batch, help="windows per step")
    add("--lr", type=float, default=defaults.lr, help="peak learning rate")
    add("--width", type=int, default=defaults.width, help="embedding width")
    add("--depth", type=int, default=defaults.depth, help="aggregator depth (frame + global pairs)")
    add("--heads", type=int, default=defaults.heads, help="attention heads")
    add("--patch", type=int, default=defaults.patch, help="patch size (pixels)")
    add("--layer-scale", type=float, default=defaults.layer_scale, help="aggregator LayerScale init")
    add("--rotation-weight", type=float, default=defaults.rotation_weight, help="quaternion slot weight")
    add(
        "--translation-weight",
        type=float,
        default=defaults.translation_weight,
        help="translation slot weight",
    )
    add("--path-weight", type=float, default=defaults.path_weight, help="translation / mean step loss weight")
    add("--point-weight", type=float, default=defaults.point_weight, help="frame-0 point-map loss weight")
    add("--flow-weight", type=float, default=defaults.flow_weight, help="patch flow-to-frame-0 loss weight")
    add("--flow-warmup", type=int, default=0, help="first N steps train the aggregator on flow alone")
    add("--min-window", type=int, default=defaults.min_window, help="shortest training window")
    add("--max-window", type=int, default=defaults.max_window, help="longest training window")
    add("--max-step", type=int, default=defaults.max_step, help="largest frame step inside a window")
    add("--rotation-jitter", type=float, default=0.0, help="fraction of windows seen through turned cameras")
    add(
        "--color-jitter",
        type=float,
        help="fraction of windows with one brightness / contrast / tint change (default 0; --resume: new)",
    )
    add("--seed", type=int, default=defaults.seed, help="random seed")
    add("--device", default=defaults.device, help="cpu or cuda")
    add("--precision", choices=("fp32", "bf16"), default=defaults.precision, help="bf16 = autocast")
    add("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    add("--render-workers", type=int, default=1, help="processes rendering the training set")
    add("--schedule-minutes", type=float, default=0.0, help="time-based schedule (one sitting, e.g. a GPU)")
    add("--out", type=Path, default=DEFAULT_OUT, help=f"output file (default {DEFAULT_OUT})")
    add("--profile", choices=sorted(PROFILES), help="named settings, e.g. gpu (flags given still win)")
    args = parser.parse_args(argv)
    steps_given = args.steps
    if args.profile:
        words = sys.argv[1:] if argv is None else argv
        given = {
            action.dest
            for action in parser._actions
            for word in words
            if any(word == o or word.startswith(o + "=") for o in action.option_strings)
        }
        for key, value in PROFILES[args.profile].items():
            if key not in given:
                setattr(args, key, value)
    if args.resume and args.state is None:
        parser.error("--resume needs --state DIR")
    args.schedule_steps = steps_given if args.resume else None
    args.resume_sequences = args.sequences if args.resume else None
    args.resume_color_jitter = args.color_jitter if args.resume else None
    if args.color_jitter is None:
        args.color_jitter = defaults.color_jitter
    if not 0.0 <= args.color_jitter <= 1.0:
        parser.error(f"--color-jitter {args.color_jitter}: expected a fraction between 0 and 1")
    if args.steps is None:
        args.steps = defaults.steps
    if args.sequences is None:
        args.sequences = defaults.sequences
    if args.sequences < 1:
        parser.error(f"--sequences {args.sequences}: expected at least 1 training street")
    return args


def main(argv: list[str] | None = None) -> Path | None:
    """Command-line entry point; returns the written path (None while the schedule is unfinished)."""
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    fields = {f.name for f in dataclasses.fields(Settings)}
    settings = Settings(**{k: v for k, v in vars(args).items() if k in fields})
    try:
        model, finished = train(
            settings,
            args.state,
            args.resume,
            args.minutes,
            args.eval_every,
            save_minutes=args.save_minutes,
            render_workers=args.render_workers,
            schedule_steps=args.schedule_steps,
            sequences=args.resume_sequences,
            color_jitter=args.resume_color_jitter,
        )
    except ResumeError as error:
        raise SystemExit(f"make_demo_checkpoint.py: {error}") from None
    if not finished:
        print(f"schedule unfinished: continue with --state {args.state} --resume", flush=True)
        return None
    scores = score_held_out(packaged_network(model))
    print(
        f"held-out clear turning routes, ATE rmse: network {scores['network']:.3f} m, "
        f"constant velocity {scores['constant_velocity']:.3f} m "
        f"(ratio {scores['network'] / scores['constant_velocity']:.2f})",
        flush=True,
    )
    size = write_checkpoint(model, args.out)
    print(f"wrote {args.out} ({size / 1e6:.1f} MB)")
    return args.out


if __name__ == "__main__":
    main()
