"""``gpa-adapt plan``: the memory plan of a training step (:mod:`gpa_adapt.plan`) or of inference."""

from __future__ import annotations

import argparse

from gpa_adapt.commands.common import arg, parse_size, recipe_arguments, recipe_from_args
from gpa_adapt.errors import ConfigError

__all__ = ["ARGUMENTS", "HELP", "run"]

HELP = "predicted memory of a recipe's training step or of inference"
ARGUMENTS = (
    *recipe_arguments(required=False),
    arg(
        "--preset",
        help="plan for a named architecture (vggt-1b, tiny) instead of backbone.source "
        "(--inference: default vggt-1b)",
    ),
    arg("--inference", action="store_true", help="plan one no-grad inference window instead"),
    arg("--window", type=int, help="--inference: frames per window"),
    arg("--max-window", action="store_true", help="--inference: print the longest window that fits --memory"),
    arg("--memory", help="--inference --max-window: budget such as 80GiB, 24GB or 512MiB"),
    arg("--size", type=parse_size, default=(154, 518), help="--inference: HEIGHTxWIDTH (default 154x518)"),
    arg("--precision", default="bf16", help="--inference: bf16 (bf16-mixed autocast, default) or fp32"),
    arg(
        "--heads",
        default="camera,depth",
        help="--inference: comma-separated heads (default camera,depth; 'none' for the aggregator only)",
    ),
    arg(
        "--all-layers",
        action="store_true",
        help="--inference: plan keeping every aggregator layer (the path before the lean one)",
    ),
)


def run(args: argparse.Namespace) -> int:
    if args.inference:
        return _inference(args)
    if not args.recipe:
        raise ConfigError("plan needs --recipe R (a training step) or --inference (a no-grad window)")
    from gpa_adapt.plan import plan_recipe

    print(plan_recipe(recipe_from_args(args), preset=args.preset).format())
    return 0


def _inference(args: argparse.Namespace) -> int:
    from gpa_adapt.backbone import VGGTConfig
    from gpa_adapt.plan_inference import inference_plan_report, parse_memory

    by_window = args.window is not None and not args.max_window and args.memory is None
    by_memory = args.window is None and args.max_window and args.memory is not None
    if not (by_window or by_memory):
        raise ConfigError("plan --inference needs --window N, or --max-window with --memory SIZE")
    heads = [h for h in args.heads.split(",") if h and h != "none"]
    config = VGGTConfig.preset(args.preset or "vggt-1b").with_heads(heads)
    memory = parse_memory(args.memory) if args.memory is not None else None
    print(
        inference_plan_report(
            config,
            args.size,
            args.precision,
            window=args.window,
            memory_bytes=memory,
            keep_all_layers=args.all_layers,
        )
    )
    return 0
