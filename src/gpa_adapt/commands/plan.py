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
        "(--inference without --recipe: default vggt-1b)",
    ),
    arg("--inference", action="store_true", help="plan one no-grad inference window instead"),
    arg("--window", type=int, help="--inference: frames per window"),
    arg("--max-window", action="store_true", help="--inference: print the longest window that fits --memory"),
    arg(
        "--memory",
        help="budget such as 24GiB, 80GB or 512MiB: with --recipe, the longest training window and the "
        "sizes and settings that fit; with --inference --max-window, the longest inference window",
    ),
    arg(
        "--device",
        choices=("cuda", "cpu"),
        help="plan for a GPU (cuda) or this machine's CPU (default: the recipe's trainer.accelerator, "
        "else cuda); it sets the optimizer implementation and what trainer.precision=auto becomes",
    ),
    arg("--size", type=parse_size, default=(154, 518), help="--inference: HEIGHTxWIDTH (default 154x518)"),
    arg(
        "--precision",
        help="--inference: bf16 (bf16-mixed autocast), fp32 or auto (default: the --recipe's "
        "trainer.precision, else bf16), resolved for --device as predict resolves it",
    ),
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
    from gpa_adapt.plan_fit import budget_report, plan_recipe
    from gpa_adapt.plan_inference import parse_memory

    recipe = recipe_from_args(args)
    if args.memory is not None:
        print(budget_report(recipe, parse_memory(args.memory), preset=args.preset, device=args.device))
        return 0
    print(plan_recipe(recipe, preset=args.preset, device=args.device).format())
    return 0


def _inference(args: argparse.Namespace) -> int:
    from gpa_adapt.backbone import VGGTConfig
    from gpa_adapt.plan_inference import inference_plan_report, parse_memory

    by_window = args.window is not None and not args.max_window and args.memory is None
    by_memory = args.window is None and args.max_window and args.memory is not None
    if not (by_window or by_memory):
        raise ConfigError("plan --inference needs --window N, or --max-window with --memory SIZE")
    heads = [h for h in args.heads.split(",") if h and h != "none"]
    if args.recipe and not args.preset:  # the recipe's own network (its checkpoint header)
        from gpa_adapt.plan_fit import recipe_network_config

        config = recipe_network_config(recipe_from_args(args)).with_heads(heads)
    else:
        config = VGGTConfig.preset(args.preset or "vggt-1b").with_heads(heads)
    memory = parse_memory(args.memory) if args.memory is not None else None
    precision, note = _inference_precision(args)
    if note:
        print(f"precision: {precision} ({note})")
    print(
        inference_plan_report(
            config,
            args.size,
            precision,
            window=args.window,
            memory_bytes=memory,
            keep_all_layers=args.all_layers,
        )
    )
    return 0


def _inference_precision(args: argparse.Namespace) -> tuple[str, str]:
    """``--precision``, else the recipe's ``trainer.precision``, else bf16; ``auto`` resolved for the
    device (``16-mixed`` is planned as bf16: the same 2-byte tensors)."""
    from gpa_adapt.precision import device_of_accelerator, resolve_precision

    precision = args.precision
    device = args.device
    if args.recipe:
        recipe = recipe_from_args(args)
        precision = precision or recipe.trainer.precision
        device = device or device_of_accelerator(recipe.trainer.accelerator or "cuda")
    aliases = {"bf16": "bf16-mixed", "fp32": "32-true", "32": "32-true"}
    precision = aliases.get(str(precision or "bf16"), str(precision or "bf16"))
    resolved, note = resolve_precision(precision, device or "cuda")
    if resolved == "16-mixed":
        return "bf16", note
    return resolved, note
