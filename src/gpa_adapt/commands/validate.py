"""``gpa-adapt validate``: :func:`gpa_adapt.adapt.validate` of a checkpoint or the recipe's backbone."""

from __future__ import annotations

import argparse
import json

from gpa_adapt.commands.common import arg, model_from_args, recipe_arguments, recipe_from_args, say

__all__ = ["ARGUMENTS", "HELP", "run"]

HELP = "the self-supervised objective and eval.sequences metrics of a model"
ARGUMENTS = (
    *recipe_arguments(),
    arg("--checkpoint", help="evaluate this checkpoint instead of the recipe's backbone"),
    arg("--out", help="folder for logs and plots (default runs/validate)"),
)


def run(args: argparse.Namespace) -> int:
    from gpa_adapt.adapt import validate

    results = validate(
        recipe_from_args(args), model_from_args(args), run_dir=args.out or "runs/validate", say=say
    )
    say(json.dumps(results["objective"], indent=2, default=float))
    return 0
