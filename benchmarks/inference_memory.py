"""Peak memory of no-grad inference: every aggregator layer kept vs only the layers the heads read.

Medium network (width 384, 6 heads, VGGT-1B's depth 24 and DPT taps 4/11/17/23, camera + depth
heads, random weights), one CPU thread, ``S`` = 10 / 50 / 100 frames at 42x126 (reduced from
154x518 so that S = 100 runs in seconds; the token count per frame is 32 instead of 412). Three
paths on the same images, measured in the same process:

* ``all, unchunked``: every layer stored, DPT head on all frames at once (the reference's path);
* ``all, chunk 8``: every layer stored, DPT head in chunks of 8 frames (this package before the
  lean path);
* ``lean``: ``VGGT.forward`` -- only :meth:`VGGT.head_layers` stored, DPT head in chunks of 8.

Peak = bytes of tensors alive at the worst moment above the weights and the input images, counted
by :func:`gpa_adapt.plan_inference.measured_peak_bytes` (profiler allocation events), next to the
plan's ``working_set``. ``lean / all`` is the ratio to ``all, unchunked``; outputs are compared
exactly (``torch.equal``) against both full paths.

    python benchmarks/inference_memory.py            # S = 10, 50, 100 (about 1 min)
    python benchmarks/inference_memory.py --quick    # S = 10, 20 (seconds)

A second table (plan only, nothing allocated) puts :func:`plan_inference_memory` for VGGT-1B at
518x518, bf16 autocast, next to the aggregator memory table VGGT publishes for an H100 (10 / 100 /
200 frames: 3.63 / 21.15 / 40.63 GB): the aggregator alone with every layer kept (the published
setting), and this package's lean camera + depth forward.
"""

from __future__ import annotations

import argparse

import torch

from gpa_adapt.backbone import VGGTConfig, build_vggt
from gpa_adapt.backbone.config import AggregatorConfig, CameraHeadConfig, DinoConfig, DPTHeadConfig
from gpa_adapt.plan_inference import measured_peak_bytes, plan_inference_memory


def medium_config() -> VGGTConfig:
    """Width 384, VGGT-1B's depth (24) and taps (4, 11, 17, 23), camera + depth heads."""
    dino = DinoConfig(img_size=70, embed_dim=384, depth=2, num_heads=6)
    agg = AggregatorConfig(img_size=70, embed_dim=384, depth=24, num_heads=6, patch_embed=dino)
    dpt = DPTHeadConfig(dim_in=768, features=64, out_channels=(48, 96, 192, 192))
    return VGGTConfig(
        img_size=70,
        embed_dim=384,
        aggregator=agg,
        camera_head=CameraHeadConfig(dim_in=768, trunk_depth=1, num_heads=6),
        depth_head=dpt,
        point_head=None,
        track_head=None,
    )


def full_path(model, images: torch.Tensor, chunk: int | None) -> dict[str, torch.Tensor]:
    """Every aggregator layer stored, then the heads (``chunk=0``: the DPT head in one piece)."""
    tokens, start = model.forward_features(images)
    depth, conf = model.depth_head(tokens, images, start, frames_chunk_size=chunk)
    return {"pose_enc": model.camera_head(tokens)[-1], "depth": depth, "depth_conf": conf}


def _equal(a: dict, b: dict) -> bool:
    return all(torch.equal(a[k], b[k]) for k in ("pose_enc", "depth", "depth_conf"))


def _max_diff(a: dict, b: dict) -> float:
    return max(float((a[k] - b[k]).abs().max()) for k in ("pose_enc", "depth", "depth_conf"))


PUBLISHED_GB = {10: 3.63, 100: 21.15, 200: 40.63}
"""VGGT's published aggregator peak on an H100, bf16, 518x518 input (GB)."""


def published_rows() -> list[dict]:
    """Plan for VGGT-1B at 518x518 bf16 next to the published aggregator table (no allocation)."""
    vggt = VGGTConfig.preset("vggt-1b")
    rows = []
    for frames, published in PUBLISHED_GB.items():
        agg_only = plan_inference_memory(
            vggt.with_heads(()), frames, (518, 518), "bf16", keep_all_layers=True
        )
        lean = plan_inference_memory(vggt.with_heads(("camera", "depth")), frames, (518, 518), "bf16")
        rows.append(
            {
                "case": f"vggt-1b S={frames} 518x518 bf16 (plan)",
                "published_gb": published,
                "plan_aggregator_all_layers_gb": agg_only.peak / 1e9,
                "plan_over_published_ratio": agg_only.peak / 1e9 / published,
                "plan_lean_camera_depth_gb": lean.peak / 1e9,
                "weights_gb": agg_only.weights / 1e9,
                "layers_gb": agg_only.kept_outputs / 1e9,
            }
        )
    print("\nVGGT-1B at 518x518, bf16 autocast: plan vs the published aggregator table (H100), GB")
    print(
        f"{'frames':>6}{'published':>11}{'plan, agg. all layers':>23}{'(weights':>10}{'layers)':>9}"
        f"{'plan/published':>16}{'plan, lean cam+depth':>22}"
    )
    for frames, r in zip(PUBLISHED_GB, rows, strict=True):
        print(
            f"{frames:>6}{r['published_gb']:>11.2f}{r['plan_aggregator_all_layers_gb']:>23.2f}"
            f"{r['weights_gb']:>10.2f}{r['layers_gb']:>9.2f}{r['plan_over_published_ratio']:>16.2f}"
            f"{r['plan_lean_camera_depth_gb']:>22.2f}"
        )
    return rows


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="S = 10, 20 only")
    parser.add_argument("--size", default="42x126", help="HEIGHTxWIDTH (default 42x126)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    hw = tuple(int(v) for v in args.size.split("x"))
    windows = (10, 20) if args.quick else (10, 50, 100)
    config = medium_config()
    torch.manual_seed(0)
    model = build_vggt(config).eval()
    rows = []
    with torch.no_grad():
        model(torch.rand(1, 2, 3, *hw))  # warm-up
        for frames in windows:
            images = torch.rand(1, frames, 3, *hw, generator=torch.Generator().manual_seed(frames))
            unchunked, peak_unchunked = measured_peak_bytes(lambda i=images: full_path(model, i, 0))
            chunked, peak_chunked = measured_peak_bytes(lambda i=images: full_path(model, i, None))
            lean, peak_lean = measured_peak_bytes(lambda i=images: model(i))
            plans = {
                "unchunked": plan_inference_memory(
                    config, frames, hw, "fp32", keep_all_layers=True, frames_chunk_size=0
                ),
                "chunked": plan_inference_memory(config, frames, hw, "fp32", keep_all_layers=True),
                "lean": plan_inference_memory(config, frames, hw, "fp32"),
            }
            rows.append(
                {
                    "case": f"S={frames} {hw[0]}x{hw[1]}",
                    "frames": frames,
                    "all_unchunked_mb": peak_unchunked / 1e6,
                    "all_chunk8_mb": peak_chunked / 1e6,
                    "lean_mb": peak_lean / 1e6,
                    "plan_unchunked_mb": plans["unchunked"].working_set / 1e6,
                    "plan_chunk8_mb": plans["chunked"].working_set / 1e6,
                    "plan_lean_mb": plans["lean"].working_set / 1e6,
                    "lean_over_all_ratio": peak_lean / peak_unchunked,
                    "lean_over_chunk8_ratio": peak_lean / peak_chunked,
                    "equal_to_chunk8": _equal(lean, chunked),
                    "equal_to_unchunked": _equal(lean, unchunked),
                    "max_diff_unchunked": _max_diff(lean, unchunked),
                }
            )
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), medium config, fp32 CPU, no grad")
    print("peak MB above weights + images (measured / plan)")
    header = (
        f"{'case':<16}{'all, unchunked':>18}{'all, chunk 8':>18}{'lean':>16}{'lean/all':>10}{'lean/ch8':>10}"
    )
    print(header + "  outputs")
    for r in rows:
        same = (
            "identical"
            if r["equal_to_chunk8"] and r["equal_to_unchunked"]
            else (
                f"= chunk-8 path: {r['equal_to_chunk8']}, vs unchunked max |d| {r['max_diff_unchunked']:.1e}"
            )
        )
        print(
            f"{r['case']:<16}"
            f"{r['all_unchunked_mb']:>9.1f} /{r['plan_unchunked_mb']:>7.1f}"
            f"{r['all_chunk8_mb']:>9.1f} /{r['plan_chunk8_mb']:>7.1f}"
            f"{r['lean_mb']:>8.1f} /{r['plan_lean_mb']:>6.1f}"
            f"{r['lean_over_all_ratio']:>10.2f}{r['lean_over_chunk8_ratio']:>10.2f}  {same}"
        )
    return rows + published_rows()


if __name__ == "__main__":
    main()
