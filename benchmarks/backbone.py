"""Forward-pass throughput of the VGGT-compatible network against a plain fp32 matmul.

Builds the VGGT-1B width network (random init; aggregator + camera + depth heads), runs one
fp32 eval/no-grad forward on ``B x S x 3 x H x W`` images, and reports the analytic FLOP count
(:func:`vggt_forward_flops`), the achieved FLOP/s, and the ratio to the FLOP/s of a
``824x1024 @ 1024x4096`` fp32 ``torch.matmul`` measured in the same process (mean over 2 s loops
just before and after the model run, so both see the same machine load).

A second table profiles one forward by part (forward hooks with ``time.perf_counter``; CPU work is
synchronous): the DINOv2 embedder, the frame and global blocks split into LayerNorms, qkv, QK-norm,
RoPE, SDPA, proj, MLP, LayerScale and the rest (residual adds, reshapes), and the heads.

    python benchmarks/backbone.py            # VGGT-1B, B=1, S=2, 154x518 (about 1-2 min on CPU)
    python benchmarks/backbone.py --quick    # same width, depth 4 (seconds)
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import torch

from gpa_adapt.backbone import VGGTConfig, build_vggt
from gpa_adapt.backbone.config import DPTHeadConfig


def _block_flops(dim: int, hidden: int, tokens: int, groups: int) -> int:
    """One pre-norm transformer block: qkv, proj, fc1, fc2 (2 FLOPs per MAC) + attention ``4 n² dim``."""
    linear = 2 * tokens * groups * (dim * 3 * dim + dim * dim + 2 * dim * hidden)
    attention = 4 * tokens * tokens * dim * groups
    return linear + attention


def _attention_flops(dim: int, tokens: int, groups: int) -> int:
    return 4 * tokens * tokens * dim * groups


def _conv(out_pixels: int, cin: int, cout: int, k: int) -> int:
    return 2 * out_pixels * cin * cout * k * k


def _dpt_flops(cfg: DPTHeadConfig, frames: int, grid_h: int, grid_w: int, height: int, width: int) -> int:
    """Convolution FLOPs of a DPT head per ``frames`` images (norms, resizes and activations ignored)."""
    oc, feats, n = cfg.out_channels, cfg.features, grid_h * grid_w
    sizes = [16 * n, 4 * n, n, math.ceil(grid_h / 2) * math.ceil(grid_w / 2)]
    flops = sum(2 * n * cfg.dim_in * c for c in oc)  # projects (1x1)
    flops += 2 * n * oc[0] * oc[0] * 16 + 2 * n * oc[1] * oc[1] * 4 + _conv(sizes[3], oc[3], oc[3], 3)
    flops += sum(_conv(s, c, feats, 3) for s, c in zip(sizes, oc, strict=True))  # layer_rn
    rcu = 2 * 9 * 2 * feats * feats  # FLOPs per pixel of one residual conv unit (two 3x3 convs)
    fused = 4 * sizes[0]
    flops += rcu * sizes[3] + 2 * feats * feats * sizes[2]  # refinenet4: RCU2 at r4, out_conv at r3 size
    flops += 2 * rcu * sizes[2] + 2 * feats * feats * sizes[1]  # refinenet3
    flops += 2 * rcu * sizes[1] + 2 * feats * feats * sizes[0]  # refinenet2
    flops += 2 * rcu * sizes[0] + 2 * feats * feats * fused  # refinenet1 (out_conv after x2)
    conv1_out = feats if cfg.feature_only else feats // 2
    flops += _conv(fused, feats, conv1_out, 3)
    if not cfg.feature_only:
        out_pixels = (grid_h * cfg.patch_size // cfg.down_ratio) * (grid_w * cfg.patch_size // cfg.down_ratio)
        flops += _conv(out_pixels, conv1_out, 32, 3) + _conv(out_pixels, 32, cfg.output_dim, 1)
    return flops * frames


def vggt_forward_flops(
    config: VGGTConfig, batch: int, frames: int, height: int, width: int, attention: bool = True
) -> int:
    """Analytic FLOPs of ``VGGT.forward`` (matmuls and convolutions; 2 FLOPs per multiply-add).

    Per block: ``2 n (4 d² + 2 d h)`` for qkv/proj/MLP and ``4 n² d`` for attention (``q kᵀ`` and
    ``softmax · v``), with ``n`` tokens per attention group. Track head not counted.
    """
    agg, dino = config.aggregator, config.aggregator.patch_embed
    grid_h, grid_w = height // agg.patch_size, width // agg.patch_size
    patches = grid_h * grid_w
    images = batch * frames
    dino_tokens = 1 + dino.num_register_tokens + patches
    tokens = 1 + agg.num_register_tokens + patches

    def block(dim: int, hidden: int, n: int, groups: int) -> int:
        return _block_flops(dim, hidden, n, groups) - (0 if attention else _attention_flops(dim, n, groups))

    flops = 2 * images * patches * 3 * dino.patch_size**2 * dino.embed_dim
    flops += dino.depth * block(dino.embed_dim, int(dino.embed_dim * dino.mlp_ratio), dino_tokens, images)
    hidden = int(agg.embed_dim * agg.mlp_ratio)
    flops += agg.depth * block(agg.embed_dim, hidden, tokens, images)
    flops += agg.depth * block(agg.embed_dim, hidden, frames * tokens, batch)
    cam = config.camera_head
    if cam is not None:
        d = cam.dim_in
        per_iter = cam.trunk_depth * block(d, int(d * cam.mlp_ratio), frames, batch)
        per_iter += 2 * images * (9 * d + d * 3 * d + d * (d // 2) + (d // 2) * 9)
        flops += cam.num_iterations * per_iter
    for head in (config.depth_head, config.point_head):
        if head is not None:
            flops += _dpt_flops(head, images, grid_h, grid_w, height, width)
    return flops


_BLOCK_PARTS = {
    "norm1": "LayerNorm",
    "norm2": "LayerNorm",
    "attn.qkv": "qkv linear",
    "attn.q_norm": "QK-norm",
    "attn.k_norm": "QK-norm",
    "attn.proj": "proj linear",
    "mlp": "MLP",
    "ls1": "LayerScale",
    "ls2": "LayerScale",
}


class PartProfile:
    """Seconds spent per part of ``VGGT.forward``, collected by forward hooks (CPU, synchronous)."""

    def __init__(self, model: torch.nn.Module) -> None:
        self.seconds: dict[str, float] = {}
        self._handles: list = []
        self._restore: list = []
        agg = model.aggregator
        self._watch(agg.patch_embed, "embed (DINOv2)")
        for kind, blocks in (("frame", agg.frame_blocks), ("global", agg.global_blocks)):
            for block in blocks:
                self._watch(block, f"{kind} blocks")
                for name, part in _BLOCK_PARTS.items():
                    self._watch(block.get_submodule(name), f"{kind}: {part}")
                self._wrap_attention(block.attn, kind)
        for name in ("camera_head", "depth_head", "point_head"):
            head = getattr(model, name, None)
            if head is not None:
                self._watch(head, name.replace("_", " "))

    def _add(self, key: str, seconds: float) -> None:
        self.seconds[key] = self.seconds.get(key, 0.0) + seconds

    def _watch(self, module: torch.nn.Module, key: str) -> None:
        starts: list[float] = []
        self._handles.append(module.register_forward_pre_hook(lambda *_: starts.append(time.perf_counter())))
        self._handles.append(
            module.register_forward_hook(lambda *_: self._add(key, time.perf_counter() - starts.pop()))
        )

    def _wrap_attention(self, attn: torch.nn.Module, kind: str) -> None:
        rope, sdpa = attn.rope, attn.attention_fn

        def timed_sdpa(q, k, v):
            start = time.perf_counter()
            out = sdpa(q, k, v)
            self._add(f"{kind}: SDPA", time.perf_counter() - start)
            return out

        attn.attention_fn = timed_sdpa
        self._restore.append((attn, "attention_fn", sdpa))
        if rope is not None:

            class _TimedRope(torch.nn.Module):
                def forward(inner, x, positions):  # noqa: N805
                    start = time.perf_counter()
                    out = rope(x, positions)
                    self._add(f"{kind}: RoPE", time.perf_counter() - start)
                    return out

            attn.rope = _TimedRope()
            self._restore.append((attn, "rope", rope))

    def remove(self) -> None:
        for handle in self._handles:
            handle.remove()
        for module, name, value in self._restore:
            setattr(module, name, value)

    def table(self, total: float) -> list[tuple[str, float]]:
        """``(part, seconds)`` rows; ``... other`` is a block group's time outside the listed parts."""
        rows = []
        for key in ("embed (DINOv2)",):
            rows.append((key, self.seconds.get(key, 0.0)))
        for kind in ("frame", "global"):
            group = self.seconds.get(f"{kind} blocks", 0.0)
            rows.append((f"{kind} blocks", group))
            parts = sorted(
                ((k, v) for k, v in self.seconds.items() if k.startswith(f"{kind}: ")), key=lambda kv: -kv[1]
            )
            rows += [(f"  {k}", v) for k, v in parts]
            rows.append((f"  {kind}: other (residual adds, reshapes)", group - sum(v for _, v in parts)))
        for key in ("camera head", "depth head", "point head"):
            if key in self.seconds:
                rows.append((key, self.seconds[key]))
        rows.append(("rest of forward", total - sum(v for k, v in rows if not k.startswith("  "))))
        return rows


def profile_forward(model: torch.nn.Module, images: torch.Tensor) -> list[tuple[str, float]]:
    """One profiled no-grad forward: per-part seconds (see :class:`PartProfile`)."""
    profile = PartProfile(model)
    try:
        with torch.no_grad():
            start = time.perf_counter()
            model(images)
            total = time.perf_counter() - start
    finally:
        profile.remove()
    return [*profile.table(total), ("total (profiled run)", total)]


def _time(fn, repeats: int) -> float:
    """Best wall time of ``repeats`` calls after one warm-up call."""
    fn()
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def _matmul_seconds(a: torch.Tensor, b: torch.Tensor, min_seconds: float) -> float:
    """Mean time of one ``a @ b`` over a loop of at least ``min_seconds`` (same load as the model run)."""
    torch.matmul(a, b)
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < min_seconds:
        torch.matmul(a, b)
        calls += 1
    return (time.perf_counter() - start) / calls


def _config(quick: bool) -> VGGTConfig:
    config = VGGTConfig.preset("vggt-1b").with_heads(("camera", "depth"))
    if not quick:
        return config
    dino = dataclasses.replace(config.aggregator.patch_embed, depth=4)
    agg = dataclasses.replace(config.aggregator, depth=4, patch_embed=dino)
    depth = dataclasses.replace(config.depth_head, intermediate_layer_idx=(0, 1, 2, 3))
    camera = dataclasses.replace(config.camera_head, trunk_depth=1)
    return dataclasses.replace(config, aggregator=agg, depth_head=depth, camera_head=camera)


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="depth 4 instead of 24 (same width)")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--frames", type=int, default=2)
    parser.add_argument("--height", type=int, default=154)
    parser.add_argument("--width", type=int, default=518)
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args(argv)
    repeats = args.repeats or (3 if args.quick else 1)
    torch.set_num_threads(args.threads)

    torch.manual_seed(0)
    config = _config(args.quick)
    model = build_vggt(config).eval()
    images = torch.rand(args.batch, args.frames, 3, args.height, args.width)
    a, b = torch.randn(824, 1024), torch.randn(1024, 4096)

    with torch.no_grad():
        before = _matmul_seconds(a, b, 2.0)
        forward_s = _time(lambda: model(images), repeats)
        matmul_s = (before + _matmul_seconds(a, b, 2.0)) / 2
    matmul_flops = 2 * 824 * 1024 * 4096
    flops = vggt_forward_flops(config, args.batch, args.frames, args.height, args.width)
    rows = [
        {
            "name": "matmul 824x1024@1024x4096 fp32",
            "seconds": matmul_s,
            "gflop": matmul_flops / 1e9,
            "gflop_per_s": matmul_flops / matmul_s / 1e9,
            "ratio": 1.0,
        },
        {
            "name": f"vggt{'(depth 4)' if args.quick else '-1b'} cam+depth B{args.batch} S{args.frames} "
            f"{args.height}x{args.width} fp32",
            "seconds": forward_s,
            "gflop": flops / 1e9,
            "gflop_per_s": flops / forward_s / 1e9,
            "ratio": (flops / forward_s) / (matmul_flops / matmul_s),
        },
    ]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"{'case':<58} {'time s':>9} {'GFLOP':>9} {'GFLOP/s':>9} {'ratio':>6}")
    for row in rows:
        print(
            f"{row['name']:<58} {row['seconds']:>9.4f} {row['gflop']:>9.1f} {row['gflop_per_s']:>9.1f} "
            f"{row['ratio']:>6.2f}"
        )
    parts = profile_forward(model, images)
    total = parts[-1][1]
    print(f"\n{'part (one profiled forward)':<46} {'s':>8} {'share':>6}")
    for name, seconds in parts:
        print(f"{name:<46} {seconds:>8.3f} {seconds / total:>6.1%}")
        rows.append({"name": f"profile {name.strip()}", "seconds": seconds, "share": seconds / total})
    return rows


if __name__ == "__main__":
    main()
