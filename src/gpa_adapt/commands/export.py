"""``gpa-adapt export``: :func:`gpa_adapt.adapt.load_module` and ``export`` to safetensors."""

from __future__ import annotations

import argparse

from gpa_adapt.commands.common import arg

__all__ = ["ARGUMENTS", "HELP", "run"]

HELP = "write a checkpoint as safetensors (recipe embedded) for load_backbone"
ARGUMENTS = (
    arg("--checkpoint", required=True, help="Lightning .ckpt (e.g. RUN/checkpoints/last.ckpt)"),
    arg("--out", required=True, help="destination .safetensors file"),
    arg("--overwrite", action="store_true", help="replace an existing file"),
)


def run(args: argparse.Namespace) -> int:
    from gpa_adapt.adapt import load_module

    path = load_module(args.checkpoint).export(args.out, overwrite=args.overwrite)
    print(f"wrote {path}")
    return 0
