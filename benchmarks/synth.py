"""Synthetic renderer speed: frames per second of ``render_sequence``, and the box-intersection stage
(tile-binned pairs vs. every ray against every box) measured in the same process.

    python benchmarks/synth.py            # 416x128, 40 frames
    python benchmarks/synth.py --full     # also 1242x375
    python benchmarks/synth.py --quick    # 208x64, 10 frames
"""

from __future__ import annotations

import argparse
import time

import torch

from gpa_adapt.synth import intrinsics_for, render_sequence
from gpa_adapt.synth.presets import resolve_knobs
from gpa_adapt.synth.raycast import camera_rays, intersect_boxes, intersect_boxes_dense
from gpa_adapt.synth.render import build_scene


def _seconds(fn, repeat: int = 1) -> float:
    start = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - start) / repeat


def _box_stage(preset: str, size: tuple[int, int], frames: int) -> tuple[float, float]:
    """Seconds per frame of the binned and the dense box intersection on the same scene."""
    knobs = resolve_knobs(preset, {})
    world, poses = build_scene(frames, 0, knobs)
    K = intrinsics_for(size).float()
    rays = camera_rays(K, *size)
    picks = range(0, frames, max(1, frames // 4))
    binned = dense = 0.0
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for i in picks:
            rotation = torch.as_tensor(poses[i][:3, :3], dtype=torch.float32)
            origin = torch.as_tensor(poses[i][:3, 3], dtype=torch.float32)
            boxes = world.boxes_at(float(world.drive.times[i]))
            directions = rays @ rotation.T
            binned += _seconds(lambda: intersect_boxes(origin, directions, boxes, rotation, K, size))  # noqa: B023
            dense += _seconds(lambda: intersect_boxes_dense(origin, directions, boxes))  # noqa: B023
    finally:
        torch.set_num_threads(previous)
    return binned / len(picks), dense / len(picks)


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="208x64, 10 frames")
    parser.add_argument("--full", action="store_true", help="also render at KITTI size 1242x375")
    parser.add_argument("--preset", default="clear")
    args = parser.parse_args(argv)
    frames = 10 if args.quick else 40
    sizes = [(64, 208)] if args.quick else [(128, 416)]
    if args.full:
        sizes.append((375, 1242))
    rows = []
    for size in sizes:
        render_s = _seconds(lambda: render_sequence(args.preset, frames=frames, size=size, seed=0))  # noqa: B023
        binned, dense = _box_stage(args.preset, size, frames)
        rows.append(
            {
                "preset": args.preset,
                "size": f"{size[1]}x{size[0]}",
                "frames": frames,
                "render_fps": frames / render_s,
                "boxes_binned_ms": 1e3 * binned,
                "boxes_dense_ms": 1e3 * dense,
                "boxes_speedup": dense / binned,
            }
        )
    header = (
        f"{'preset':<7} {'size':>9} {'frames':>6} {'fps':>7} {'boxes ms':>9} {'dense ms':>9} {'ratio':>6}"
    )
    print(header)
    for r in rows:
        print(
            f"{r['preset']:<7} {r['size']:>9} {r['frames']:>6} {r['render_fps']:>7.2f} "
            f"{r['boxes_binned_ms']:>9.1f} {r['boxes_dense_ms']:>9.1f} {r['boxes_speedup']:>5.1f}x"
        )
    return rows


if __name__ == "__main__":
    main()
