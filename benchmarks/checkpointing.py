"""Activation checkpointing: memory saved vs time added for one training step (CPU, fp32).

Runs forward + backward of a small VGGT-style network (embed 192, 8 alternation steps, camera +
depth heads, everything trainable) on one window, once with and once without
``aggregator.gradient_checkpointing``, each in a fresh subprocess that reports its peak-RSS (VmHWM) increment
over the resident size before the step and the best step time. The memory plan's prediction
(:func:`gpa_adapt.plan.plan_memory`, ``working_set``) is printed next to each measurement.

    python benchmarks/checkpointing.py            # 8 frames of 112x168, best of 3
    python benchmarks/checkpointing.py --quick    # 6 frames of 84x126, best of 2
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import torch

from gpa_adapt.backbone import VGGTConfig, build_vggt
from gpa_adapt.backbone.config import AggregatorConfig, CameraHeadConfig, DinoConfig, DPTHeadConfig
from gpa_adapt.plan import plan_memory

TRAINABLE = ["*"]


def small_config() -> VGGTConfig:
    """Embed 192, depth 8, 4 heads, a 2-block embedder, a light DPT depth head and the camera head."""
    dpt = DPTHeadConfig(
        dim_in=384, features=16, out_channels=(16, 32, 64, 64), intermediate_layer_idx=(1, 3, 5, 7)
    )
    return VGGTConfig(
        img_size=224,
        embed_dim=192,
        aggregator=AggregatorConfig(
            img_size=224,
            embed_dim=192,
            depth=8,
            num_heads=4,
            patch_embed=DinoConfig(img_size=224, embed_dim=192, depth=2, num_heads=4),
        ),
        camera_head=CameraHeadConfig(dim_in=384, trunk_depth=1, num_heads=4),
        depth_head=dpt,
        point_head=None,
        track_head=None,
    )


def _status_bytes(field: str) -> int:
    """``VmRSS`` / ``VmHWM`` of this process. VmHWM (the peak) belongs to the address space created
    by ``exec``, unlike ``ru_maxrss``, which a child inherits from a large parent process."""
    with open("/proc/self/status") as f:
        line = next(line for line in f if line.startswith(field + ":"))
    return int(line.split()[1]) * 1024


def child(spec: dict) -> dict:
    """One configuration in this process: peak-RSS increment of the first step, best step time."""
    torch.manual_seed(0)
    torch.set_num_threads(spec["threads"])
    model = build_vggt(small_config()).train()
    model.aggregator.gradient_checkpointing = spec["checkpointing"]

    def step(frames: int, hw: tuple[int, int]) -> None:
        out = model(torch.rand(1, frames, 3, *hw))
        (out["depth"].mean() + out["pose_enc"].mean()).backward()
        for p in model.parameters():
            p.grad = None

    step(2, (28, 28))
    before = _status_bytes("VmRSS")
    step(spec["frames"], spec["hw"])
    peak = _status_bytes("VmHWM") - before
    best = float("inf")
    for _ in range(spec["repeats"]):
        start = time.perf_counter()
        step(spec["frames"], spec["hw"])
        best = min(best, time.perf_counter() - start)
    return {"peak_bytes": peak, "step_s": best}


def run_child(spec: dict) -> dict:
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536", OMP_NUM_THREADS=str(spec["threads"]))
    result = subprocess.run(
        [sys.executable, __file__, "--child", json.dumps(spec)],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    if result.returncode:
        raise RuntimeError(f"checkpointing child failed: {result.stderr[-1500:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="6 frames of 84x126, best of 2")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(child(json.loads(args.child))))
        return []
    frames, hw, repeats = (6, (84, 126), 2) if args.quick else (8, (112, 168), 3)
    rows = []
    for checkpointing in (False, True):
        spec = {"checkpointing": checkpointing, "frames": frames, "hw": hw, "repeats": repeats}
        measured = run_child({**spec, "threads": args.threads})
        plan = plan_memory(
            small_config(),
            TRAINABLE,
            window=frames,
            image_hw=hw,
            precision="32-true",
            checkpointing=checkpointing,
        )
        rows.append(
            {
                "case": "checkpointing" if checkpointing else "no checkpointing",
                "peak_mb": measured["peak_bytes"] / 1e6,
                "plan_mb": plan.working_set / 1e6,
                "step_s": measured["step_s"],
            }
        )
    base, ckpt = rows
    for row in rows:
        row["memory_ratio"] = row["peak_mb"] / base["peak_mb"]
        row["time_ratio"] = row["step_s"] / base["step_s"]
    rows.append(
        {
            "case": "summary",
            "memory_saved": 1 - ckpt["peak_mb"] / base["peak_mb"],
            "time_added": ckpt["step_s"] / base["step_s"] - 1,
            "ratio": (1 - ckpt["peak_mb"] / base["peak_mb"]) / max(ckpt["step_s"] / base["step_s"] - 1, 1e-9),
        }
    )
    print(f"forward+backward, everything trainable, fp32, {frames} frames of {hw[0]}x{hw[1]}")
    print(f"{'case':<18}{'peak MB':>9}{'plan MB':>9}{'step s':>8}{'mem x':>7}{'time x':>7}")
    for row in rows[:2]:
        print(
            f"{row['case']:<18}{row['peak_mb']:>9.1f}{row['plan_mb']:>9.1f}{row['step_s']:>8.2f}"
            f"{row['memory_ratio']:>7.2f}{row['time_ratio']:>7.2f}"
        )
    summary = rows[2]
    print(f"memory saved {summary['memory_saved']:.0%}, time added {summary['time_added']:.0%}")
    return rows


if __name__ == "__main__":
    main()
