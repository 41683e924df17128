"""Peak host memory of ``load_backbone`` relative to the checkpoint size.

Writes a random-weight checkpoint tensor by tensor (VGGT-1B, about 5 GB; ``--quick``: VGGT-1B widths
with 4 aggregator layers and only camera and depth heads, about 1 GB) to a temporary folder, then
loads it in fresh subprocesses and reads their peak resident memory
(``resource.getrusage(RUSAGE_SELF).ru_maxrss``):

* ``import only``: the interpreter with torch and gpa_adapt imported (the fixed overhead);
* ``load_backbone``: the meta-device loader of this package (target: peak < 1.3 x file size);
* ``naive`` (``--quick`` or ``--naive``): ``build_vggt`` with random init, ``safetensors.torch.load_file``,
  ``load_state_dict`` -- the usual recipe, for comparison.

The full VGGT-1B file has no config in its metadata, so the loader infers the config from shapes;
the ``--quick`` file stores its config in the metadata. The temporary folder is deleted afterwards.

Usage: ``python benchmarks/load_memory.py [--quick] [--naive] [--dir DIR]``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_CHILD = r"""
import json, resource, sys, time

import torch
from safetensors import safe_open

from gpa_adapt.backbone.config import VGGTConfig
from gpa_adapt.backbone.loading import CONFIG_METADATA_KEY, infer_config, load_backbone
from gpa_adapt.backbone.loading import read_checkpoint_shapes
from gpa_adapt.backbone.vggt import build_vggt


def peak_rss():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def naive(path):
    from safetensors.torch import load_file

    with safe_open(path, "pt") as f:
        stored = (f.metadata() or {}).get(CONFIG_METADATA_KEY)
    if stored:
        config = VGGTConfig.from_dict(json.loads(stored))
    else:
        config = infer_config(read_checkpoint_shapes(path))
    model = build_vggt(config)
    state = load_file(path)
    model.load_state_dict(state)
    return len(state)


mode, path = sys.argv[1], sys.argv[2]
before = peak_rss()
start = time.perf_counter()
if mode == "load_backbone":
    tensors = len(load_backbone(path).state_dict())
elif mode == "naive":
    tensors = naive(path)
else:
    tensors = 0
seconds = time.perf_counter() - start
print(json.dumps({"before": before, "peak": peak_rss(), "seconds": seconds, "tensors": tensors}))
"""


def _quick_config():
    from gpa_adapt.backbone.config import VGGTConfig

    config = VGGTConfig.preset("vggt-1b").with_heads(["camera", "depth"])
    config.aggregator.depth = 4
    config.aggregator.patch_embed.depth = 4
    config.camera_head.trunk_depth = 1
    config.depth_head.intermediate_layer_idx = (0, 1, 2, 3)
    return config


def write_random_checkpoint(path: Path, quick: bool) -> int:
    """Random weights with the state-dict layout of the benchmark config; only one tensor in memory."""
    import torch

    from gpa_adapt.backbone.config import VGGTConfig
    from gpa_adapt.backbone.loading import CONFIG_METADATA_KEY, write_safetensors
    from gpa_adapt.backbone.vggt import build_vggt

    config = _quick_config() if quick else VGGTConfig.preset("vggt-1b")
    with torch.device("meta"):
        shapes = {name: (tuple(t.shape), t.dtype) for name, t in build_vggt(config).state_dict().items()}
    generator = torch.Generator().manual_seed(0)

    def produce(name: str) -> torch.Tensor:
        shape, dtype = shapes[name]
        return torch.empty(shape, dtype=dtype).normal_(0.0, 0.02, generator=generator)

    metadata = {CONFIG_METADATA_KEY: json.dumps(config.to_dict())} if quick else None
    return write_safetensors(path, shapes, produce, metadata)


def _measure(mode: str, path: Path) -> dict:
    """Run one mode in a fresh interpreter; returns its peak RSS before/after and load time."""
    result = subprocess.run(
        [sys.executable, "-c", _CHILD, mode, str(path)], capture_output=True, text=True, check=False
    )
    if result.returncode != 0:
        raise RuntimeError(f"{mode} failed (exit {result.returncode}):\n{result.stderr[-3000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="about 1 GB instead of the 5 GB VGGT-1B file")
    parser.add_argument("--naive", action="store_true", help="also measure the naive recipe on the full file")
    parser.add_argument(
        "--dir", default=None, help="folder for the temporary checkpoint (default: system temp)"
    )
    args = parser.parse_args(argv)

    folder = Path(tempfile.mkdtemp(prefix="gpa-load-memory-", dir=args.dir))
    rows: list[dict] = []
    try:
        path = folder / "model.safetensors"
        start = time.perf_counter()
        size = write_random_checkpoint(path, args.quick)
        write_s = time.perf_counter() - start
        modes = ["import only", "load_backbone"] + (["naive"] if args.quick or args.naive else [])
        for mode in modes:
            m = _measure(mode.replace("import only", "import"), path)
            rows.append(
                {
                    "mode": mode,
                    "file_gb": size / 1e9,
                    "peak_rss_gb": m["peak"] / 1e9,
                    "peak_over_file": m["peak"] / size,
                    "added_over_file": (m["peak"] - m["before"]) / size,
                    "seconds": m["seconds"],
                    "tensors": m["tensors"],
                }
            )
    finally:
        shutil.rmtree(folder, ignore_errors=True)

    print(
        f"checkpoint: {'quick config' if args.quick else 'VGGT-1B'}, {size / 1e9:.2f} GB, "
        f"written in {write_s:.1f} s"
    )
    print(
        f"{'mode':<14} {'peak RSS GB':>11} {'peak/file':>9} {'(peak-imports)/file':>20} "
        f"{'load s':>7} {'tensors':>8}"
    )
    for r in rows:
        print(
            f"{r['mode']:<14} {r['peak_rss_gb']:>11.2f} {r['peak_over_file']:>9.3f} "
            f"{r['added_over_file']:>20.3f} {r['seconds']:>7.1f} {r['tensors']:>8d}"
        )
    loader = next(r for r in rows if r["mode"] == "load_backbone")
    print(f"load_backbone peak / file size = {loader['peak_over_file']:.3f} (target < 1.3)")
    return rows


if __name__ == "__main__":
    main()
