"""Speed-up and output deviation of token merging in the global blocks (training-free option).

For the tiny preset and a medium network (embed 384, depth 12, 6 heads), times one no-grad
aggregator forward on ``S`` = 10 / 50 / 100 synthetic frames with and without
``enable_token_merging(ratio=0.5)`` (the baseline is measured in the same process), and reports the
attended-token fraction and the relative deviation of the last aggregator output. A last row runs
the whole tiny model (camera + depth heads) and reports the pose-encoding and depth deviation:
with random weights an ATE would be meaningless, so the deviation stands in for the accuracy cost
unless a pretrained demo checkpoint is found under ``src/gpa_adapt/assets/`` (then the chained
``predict_trajectory`` ATE with and without merging is reported too).

    python benchmarks/merging.py            # 70x210 images, best of 3
    python benchmarks/merging.py --quick    # 42x126 images, best of 2
    python benchmarks/merging.py --quick --frames 100 200 --peak --only medium   # long windows

``--peak`` adds the aggregator's no-grad peak (tensor bytes alive above weights and images, from
profiler allocation events; only the last layer kept, so the block working set dominates) with and
without merging.
"""

from __future__ import annotations

import argparse
import functools
import time
from pathlib import Path

import torch

from gpa_adapt.backbone import VGGTConfig, build_vggt
from gpa_adapt.backbone.config import AggregatorConfig, DinoConfig
from gpa_adapt.backbone.merging import enable_token_merging
from gpa_adapt.plan_inference import measured_peak_bytes

ASSETS = Path(__file__).resolve().parents[1] / "src" / "gpa_adapt" / "assets"


def medium_config() -> VGGTConfig:
    """Embed 384, 12 alternation steps, 6 heads (head dim 64), a 2-block embedder; no heads."""
    dino = DinoConfig(img_size=70, embed_dim=384, depth=2, num_heads=6)
    agg = AggregatorConfig(img_size=70, embed_dim=384, depth=12, num_heads=6, patch_embed=dino)
    return VGGTConfig(
        img_size=70,
        embed_dim=384,
        aggregator=agg,
        camera_head=None,
        depth_head=None,
        point_head=None,
        track_head=None,
    )


@functools.cache
def _rendered(hw: tuple[int, int], frames: int = 100) -> torch.Tensor:
    try:
        from gpa_adapt.synth import render_sequence

        return render_sequence(frames=frames, size=hw, seed=0).images[None].float()
    except ImportError:
        return torch.rand(1, frames, 3, *hw, generator=torch.Generator().manual_seed(0))


def synthetic_images(frames: int, hw: tuple[int, int]) -> torch.Tensor:
    """``(1, S, 3, H, W)`` frames of a rendered street (random noise if the renderer is unavailable)."""
    return _rendered(tuple(hw), max(100, frames))[:, :frames]


def _time(fn, repeats: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-12))


def _peak(model, images, merging: bool, ratio: float) -> int:
    last = (len(model.aggregator.global_blocks) - 1,)
    if not merging:
        return measured_peak_bytes(lambda: model.aggregator(images, last))[1]
    with enable_token_merging(model, ratio=ratio):
        return measured_peak_bytes(lambda: model.aggregator(images, last))[1]


def speed_rows(
    name: str, model, frames_list, hw, ratio: float, repeats: int, peak: bool = False
) -> list[dict]:
    """One row per ``S``: aggregator time with and without merging, attended fraction, deviation."""
    rows = []
    with torch.no_grad():
        model.aggregator(synthetic_images(2, hw))  # warm-up
        for frames in frames_list:
            images = synthetic_images(frames, hw)
            base_s = merged_s = float("inf")
            for _ in range(repeats):  # interleaved, best of each: robust to a shared, noisy CPU
                seconds, (base, _) = _time(lambda images=images: model.aggregator(images), 1)
                base_s = min(base_s, seconds)
                with enable_token_merging(model, ratio=ratio) as handle:
                    seconds, (merged, _) = _time(lambda images=images: model.aggregator(images), 1)
                merged_s = min(merged_s, seconds)
            rows.append(
                {
                    "case": f"{name} S={frames}",
                    "config": name,
                    "frames": frames,
                    "tokens": handle.attention.last_tokens,
                    "attended": handle.attention.last_attended,
                    "base_s": base_s,
                    "merged_s": merged_s,
                    "ratio": base_s / merged_s,
                    "token_dev": _relative(merged[-1], base[-1]),
                }
            )
            if peak:
                rows[-1]["base_peak_mb"] = _peak(model, images, False, ratio) / 1e6
                rows[-1]["merged_peak_mb"] = _peak(model, images, True, ratio) / 1e6
                rows[-1]["peak_ratio"] = rows[-1]["merged_peak_mb"] / rows[-1]["base_peak_mb"]
    return rows


def deviation_row(hw, ratio: float, frames: int = 10) -> dict:
    """Pose-encoding and depth deviation of the whole tiny model (random weights) with merging."""
    torch.manual_seed(0)
    model = build_vggt(VGGTConfig.preset("tiny").with_heads(["camera", "depth"])).eval()
    images = synthetic_images(frames, hw)
    with torch.no_grad():
        base = model(images)
        with enable_token_merging(model, ratio=ratio):
            merged = model(images)
    return {
        "case": f"tiny outputs S={frames}",
        "config": "tiny",
        "frames": frames,
        "pose_dev": _relative(merged["pose_enc"], base["pose_enc"]),
        "depth_dev": _relative(merged["depth"], base["depth"]),
        "ratio": float("nan"),
    }


def ate_rows(ratio: float) -> list[dict]:
    """Chained-inference ATE with and without merging, only when a pretrained demo checkpoint exists."""
    checkpoints = sorted(ASSETS.glob("*.safetensors"))
    if not checkpoints:
        return []
    from gpa_adapt.backbone import load_backbone
    from gpa_adapt.inference import predict_trajectory
    from gpa_adapt.metrics.align import align_trajectory
    from gpa_adapt.metrics.errors import position_errors
    from gpa_adapt.synth import render_sequence

    model = load_backbone(str(checkpoints[0])).eval()
    sequence = render_sequence(frames=30, size=(70, 210), seed=1)
    rows = []
    for merge in (False, True):
        handle = enable_token_merging(model, ratio=ratio) if merge else None
        start = time.perf_counter()
        pred = predict_trajectory(model, sequence, window=10, progress=False)
        seconds = time.perf_counter() - start
        if handle is not None:
            handle.remove()
        gt = sequence.poses[pred.frame_ids]
        aligned, _ = align_trajectory(pred.poses, gt, "sim3")
        ate = float(position_errors(aligned, gt).pow(2).mean().sqrt())
        rows.append({"case": f"{checkpoints[0].name} ATE merged={merge}", "ate_m": ate, "seconds": seconds})
    rows[1]["ratio"] = rows[1]["ate_m"] / max(rows[0]["ate_m"], 1e-12)
    return rows


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="42x126 images, best of 2")
    parser.add_argument("--ratio", type=float, default=0.5, help="fraction of tokens merged away")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: steadier on a shared CPU)")
    parser.add_argument("--frames", type=int, nargs="+", default=[10, 50, 100], help="window lengths S")
    parser.add_argument("--peak", action="store_true", help="also measure the no-grad peak memory")
    parser.add_argument("--only", choices=["tiny", "medium"], help="one network only (no output rows)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    hw = (42, 126) if args.quick else (70, 210)
    repeats = 2 if args.quick else 3
    torch.manual_seed(0)
    tiny = build_vggt(VGGTConfig.preset("tiny").with_heads([])).eval()
    medium = build_vggt(medium_config()).eval()
    rows = []
    for name, model in (("tiny", tiny), ("medium", medium)):
        if args.only in (None, name):
            rows += speed_rows(name, model, args.frames, hw, args.ratio, repeats, args.peak)
    if args.only is None:
        rows.append(deviation_row(hw, args.ratio))
        try:
            rows += ate_rows(args.ratio)
        except Exception as err:  # a demo checkpoint of another format must not sink the benchmark
            rows.append({"case": "ATE (demo checkpoint)", "error": f"{type(err).__name__}: {err}"})
    print(f"token merging ratio {args.ratio}, images {hw[0]}x{hw[1]}, aggregator forward (no grad)")
    header = (
        ("tokens", 8),
        ("attended", 9),
        ("base s", 9),
        ("merged s", 9),
        ("speed-up", 9),
        ("deviation", 11),
    )
    print(f"{'case':<20}" + "".join(f"{name:>{width}}" for name, width in header))
    for row in rows:
        if "base_s" in row:
            print(
                f"{row['case']:<20}{row['tokens']:>8}{row['attended']:>9}{row['base_s']:>9.3f}"
                f"{row['merged_s']:>9.3f}{row['ratio']:>9.2f}{row['token_dev']:>11.2e}"
                + (
                    f"  peak {row['base_peak_mb']:.1f} -> {row['merged_peak_mb']:.1f} MB"
                    if "base_peak_mb" in row
                    else ""
                )
            )
        elif "pose_dev" in row:
            print(f"{row['case']:<20} pose_enc deviation {row['pose_dev']:.2e}, depth {row['depth_dev']:.2e}")
        elif "error" in row:
            print(f"{row['case']:<20} failed: {row['error']}")
        else:
            print(f"{row['case']:<20} ATE {row['ate_m']:.4f} m in {row['seconds']:.1f} s")
    return rows


if __name__ == "__main__":
    main()
