"""``gpa-adapt fit``: :func:`gpa_adapt.adapt.fit` into a run folder."""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from gpa_adapt.commands.common import arg, recipe_arguments, recipe_from_args
from gpa_adapt.errors import ConfigError

__all__ = ["ARGUMENTS", "HELP", "RUN_DIR_ENV", "run"]

RUN_DIR_ENV = "GPA_ADAPT_RUN_DIR"
"""Lightning's DDP children re-execute the command; they inherit the run folder through it."""

HELP = "adapt a checkpoint self-supervised (scores before/after and baselines)"
ARGUMENTS = (
    *recipe_arguments(),
    arg("--out", help="run folder (default runs/<recipe>-<time>)"),
    arg("--resume", action="store_true", help="continue RUN/checkpoints/last.ckpt (same global step)"),
    arg("--ckpt-path", help="a Lightning checkpoint to continue from (instead of --resume)"),
    arg("--tensorboard", action="store_true", help="also log to TensorBoard (needs tensorboard)"),
)


def run(args: argparse.Namespace) -> int:
    from gpa_adapt.adapt import fit

    if args.resume and not args.out and RUN_DIR_ENV not in os.environ:
        raise ConfigError("--resume needs --out RUN_DIR (the run folder to continue)")
    recipe = recipe_from_args(args)
    inherited = os.environ.get(RUN_DIR_ENV)
    run_dir = (
        inherited or args.out or Path("runs") / f"{Path(args.recipe).stem}-{time.strftime('%Y%m%d-%H%M%S')}"
    )
    os.environ[RUN_DIR_ENV] = str(Path(run_dir).resolve())
    try:
        fit(
            recipe,
            os.environ[RUN_DIR_ENV],
            resume=args.resume,
            ckpt_path=args.ckpt_path,
            tensorboard=args.tensorboard,
        )
    finally:
        if inherited is None:
            os.environ.pop(RUN_DIR_ENV, None)
    return 0
