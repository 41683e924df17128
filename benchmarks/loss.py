"""Forward + backward of the full GPA loss: batched over all pairs vs a per-pair Python loop.

Both variants compute the same reconstruction objective (photo·(1-geo) + λ_geo·geo with temporal
decay, per-pixel min over sources, auto-mask, mean over V, plus smoothness); the script checks
that their values agree before timing. ``batched, 1 chunk`` is the batched loss with
``pair_chunk=0`` (all pairs in one chunk), to show what the cache-sized chunks of the photometric
error buy on CPU; its value must equal the chunked one exactly. Time is the median wall time of
forward + backward (depth and poses require gradients). Memory is the growth of the peak resident
set size (VmHWM after resetting it, ``ru_maxrss`` where that is impossible) of a fresh subprocess
during one forward + backward, after inputs are built and the loss has run once on a tiny window
(so imports and allocator start-up are excluded); it measures CPU memory, not CUDA memory.

    python benchmarks/loss.py            # S=10, K=3 anchors, 154x518
    python benchmarks/loss.py --quick    # S=6, 64x208
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from typing import Any

import torch

from gpa_adapt.geometry import inverse_warp, make_se3, so3_exp
from gpa_adapt.losses import GPALoss, photometric_error
from gpa_adapt.losses.aggregation import MinSelect
from gpa_adapt.losses.smoothness import edge_aware_smoothness

CONFIG = {"terms": {"automask": {"noise": 0.0}}}
VARIANTS = {"loop": "per-pair loop", "batched": "batched", "unchunked": "batched, 1 chunk"}


def make_loss(variant: str) -> GPALoss:
    """The loss of a variant: ``unchunked`` forces one chunk over all pairs (``pair_chunk=0``)."""
    return GPALoss.from_config({**CONFIG, "pair_chunk": 0} if variant == "unchunked" else CONFIG)


def make_batch(frames: int, height: int, width: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """A random-texture window with plausible depth and a forward drive (values only matter for speed)."""
    g = torch.Generator().manual_seed(seed)
    focal = 0.58 * width
    K = torch.tensor([[[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]]])
    rotation = so3_exp(0.01 * torch.randn(frames, 3, generator=g))
    translation = torch.stack([torch.zeros(frames), torch.zeros(frames), 0.8 * torch.arange(frames)], dim=-1)
    poses = make_se3(rotation, translation)
    poses[0] = torch.eye(4)
    return {
        "images": torch.rand(1, frames, 3, height, width, generator=g),
        "depth": (5.0 + 20.0 * torch.rand(1, frames, height, width, generator=g)).requires_grad_(True),
        "poses": poses[None].requires_grad_(True),
        "intrinsics": K,
    }


def per_pair_loss(loss: GPALoss, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """The same objective as ``loss`` (default terms, no conf) with one warp call per pair."""
    images, depth, poses, K = batch["images"], batch["depth"], batch["poses"], batch["intrinsics"]
    pairs = loss.pairs(images.shape[1])
    lambda_geo = loss.weights["geo"]
    alpha = loss.terms["decay"].alpha
    reduce = MinSelect("min")
    total_sum, total_count = images.new_zeros(()), 0
    for row, target in enumerate(pairs.targets.tolist()):
        costs, valids, photos, identities = [], [], [], []
        for column in range(pairs.group_pairs.shape[1]):
            if not pairs.group_mask[row, column]:
                continue
            source = int(pairs.source_idx[pairs.group_pairs[row, column]])
            T = torch.linalg.inv(poses[:, source]) @ poses[:, target]
            out = inverse_warp(images[:, source], depth[:, source], depth[:, target], T, K, K)
            photo = photometric_error(images[:, target], out.warped)
            geo = (
                (out.computed_depth - out.sampled_depth).abs() / (out.computed_depth + out.sampled_depth)
            ).clamp(0, 1)
            geo = geo.masked_fill(~out.valid, 0.0)
            decay = torch.exp(torch.tensor(-alpha * (abs(target - source) - 1)))
            costs.append(decay * (photo * (1 - geo.detach()) + lambda_geo * geo))
            valids.append(out.valid)
            photos.append(photo.detach())
            with torch.no_grad():
                identities.append(photometric_error(images[:, target], images[:, source]))
        cost, valid = torch.stack(costs, 1)[:, None], torch.stack(valids, 1)[:, None]
        best, any_valid, _ = reduce(cost, valid)
        best_photo, _, _ = reduce(torch.stack(photos, 1)[:, None], valid)
        identity = torch.stack(identities, 1)[:, None].min(dim=2).values
        keep = any_valid & (best_photo < identity)
        weight = float(pairs.target_weight[row])
        total_sum = total_sum + (weight * best).masked_fill(~keep, 0.0).sum()
        total_count += int(keep.sum())
    disp = 1.0 / depth
    smooth = edge_aware_smoothness(disp, images)
    return (
        total_sum / max(total_count, 1)
        + loss.weights["smooth"] * smooth
        + loss.weights["pose_smooth"] * loss.terms["pose_smooth"](_PoseCtx(batch))
    )


class _PoseCtx:
    """What the pose-smoothness term reads (the loop baseline reuses the term itself)."""

    def __init__(self, batch: dict[str, torch.Tensor]) -> None:
        from gpa_adapt.losses import as_loss_batch

        self.batch = as_loss_batch(batch)


def run_variant(variant: str, loss: GPALoss, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    for key in ("depth", "poses"):
        batch[key].grad = None
    value = per_pair_loss(loss, batch) if variant == "loop" else loss(batch).total
    value.backward()
    return value.detach()


def time_variant(variant: str, frames: int, height: int, width: int, repeats: int) -> float:
    loss = make_loss(variant)
    batch = make_batch(frames, height, width)
    run_variant(variant, loss, batch)  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run_variant(variant, loss, batch)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def child_memory(variant: str, frames: int, height: int, width: int) -> float:
    """Peak-RSS growth (MiB) of one forward + backward, measured in this (fresh) process.

    On Linux the peak (VmHWM) is first reset to the current RSS through ``/proc/self/clear_refs``,
    so import-time transients do not hide the loss's own peak; elsewhere ``ru_maxrss`` is used.
    """
    loss = make_loss(variant)
    run_variant(variant, loss, make_batch(frames, 16, 32))
    batch = make_batch(frames, height, width)
    try:
        with open("/proc/self/clear_refs", "w") as clear:
            clear.write("5")
        before = _status_kib("VmRSS")
        run_variant(variant, loss, batch)
        return (_status_kib("VmHWM") - before) / 1024.0
    except OSError:
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        run_variant(variant, loss, batch)
        return (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024.0  # KiB on Linux


def memory_in_subprocess(variant: str, frames: int, height: int, width: int) -> float:
    cmd = [
        sys.executable,
        __file__,
        "--child",
        variant,
        "--frames",
        str(frames),
        "--size",
        str(height),
        str(width),
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return float(json.loads(result.stdout.strip().splitlines()[-1])["peak_rss_delta_mib"])


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="S=6 at 64x208")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch default)")
    parser.add_argument("--child", choices=sorted(VARIANTS), help=argparse.SUPPRESS)
    parser.add_argument("--frames", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--size", type=int, nargs=2, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    frames, (height, width) = (6, (64, 208)) if args.quick else (10, (154, 518))
    frames = args.frames or frames
    height, width = args.size or (height, width)
    if args.child:
        print(json.dumps({"peak_rss_delta_mib": child_memory(args.child, frames, height, width)}))
        return []

    loss = GPALoss.from_config(CONFIG)
    check = make_batch(frames, 32, 96, seed=1)
    batched_value = loss(check).total.item()
    loop_value = per_pair_loss(loss, check).item()
    assert abs(batched_value - loop_value) <= 1e-5 * abs(loop_value), (batched_value, loop_value)
    unchunked_value = make_loss("unchunked")(check).total.item()
    assert unchunked_value == batched_value, (unchunked_value, batched_value)

    pairs = loss.pairs(frames).num_pairs
    rows = []
    for variant in VARIANTS:
        seconds = time_variant(variant, frames, height, width, args.repeats)
        rows.append(
            {
                "variant": VARIANTS[variant],
                "S": frames,
                "pairs": pairs,
                "size": f"{height}x{width}",
                "fwd_bwd_ms": 1000 * seconds,
                "peak_rss_delta_mib": memory_in_subprocess(variant, frames, height, width),
                "threads": torch.get_num_threads(),
            }
        )
    baseline = rows[0]["fwd_bwd_ms"]
    for row in rows:
        row["speedup_vs_loop"] = baseline / row["fwd_bwd_ms"]
    print(f"values agree: batched {batched_value:.6f} vs loop {loop_value:.6f}")
    header = ("variant", "S", "pairs", "size", "fwd+bwd ms", "speedup", "peak RSS +MiB")
    print(f"{header[0]:<16} " + " ".join(f"{h:>{w}}" for h, w in zip(header[1:], (3, 5, 8, 11, 8, 14))))
    for row in rows:
        print(
            f"{row['variant']:<16} {row['S']:>3} {row['pairs']:>5} {row['size']:>8} "
            f"{row['fwd_bwd_ms']:>11.1f} {row['speedup_vs_loop']:>7.2f}x {row['peak_rss_delta_mib']:>14.1f}"
        )
    return rows


if __name__ == "__main__":
    main()
