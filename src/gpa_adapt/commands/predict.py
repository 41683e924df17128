"""``gpa-adapt predict``: :func:`gpa_adapt.inference.run_prediction` of one sequence."""

from __future__ import annotations

import argparse
from pathlib import Path

from gpa_adapt.commands.common import OneOf, arg, model_from_args, say

__all__ = ["ARGUMENTS", "HELP", "run"]

HELP = "trajectory and depth of a sequence (poses.txt, poses_tum.txt, depth/)"
ARGUMENTS = (
    OneOf(
        (
            arg("--checkpoint", help="exported .safetensors or Lightning .ckpt"),
            arg("--recipe", help="use the recipe's backbone as it is"),
        ),
        required=True,
    ),
    arg("overrides", nargs="*", metavar="KEY=VALUE", help="recipe overrides (heads.mode=vggt, ...)"),
    arg("--sequence", required=True, help="sequence path or spec (kitti:/data/07, synth:urban?frames=40)"),
    arg("--out", required=True, help="output folder"),
    arg("--window", type=int, help="frames per window (default: the recipe's eval.window)"),
    arg("--overwrite", action="store_true", help="replace the prediction files of a non-empty --out"),
    arg("--optimize", action="store_true", help="fuse overlapping windows in a Sim(3) pose graph (no loops)"),
    arg(
        "--loop-closure",
        action="store_true",
        help="pose graph with loop closure (detected, verified, robust); writes loops.txt",
    ),
)


def run(args: argparse.Namespace) -> int:
    from gpa_adapt.data import open_sequence
    from gpa_adapt.inference import run_prediction

    module = model_from_args(args)
    section = module.recipe.eval
    out = run_prediction(
        module,
        open_sequence(args.sequence),
        Path(args.out),
        window=args.window or section.window,
        overlap=section.overlap,
        resize=tuple(section.resize) if section.resize else None,
        overwrite=args.overwrite,
        optimize=args.optimize,
        loop_closure=args.loop_closure,
    )
    extra = ", loops.txt" if args.loop_closure else ""
    say(f"wrote {out / 'poses.txt'}, poses_tum.txt, depth/{extra}")
    return 0
