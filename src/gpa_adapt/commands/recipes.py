"""``gpa-adapt recipes``: :func:`gpa_adapt.recipe.list_recipes`, or one recipe resolved."""

from __future__ import annotations

import argparse

from gpa_adapt.commands.common import recipe_arguments, recipe_from_args

__all__ = ["ARGUMENTS", "HELP", "run"]

HELP = "list packaged recipes, or print one resolved (--recipe R [overrides])"
ARGUMENTS = recipe_arguments(required=False)


def run(args: argparse.Namespace) -> int:
    from gpa_adapt.recipe import list_recipes, recipe_to_yaml

    if args.recipe:
        print(recipe_to_yaml(recipe_from_args(args)), end="")
    else:
        print("\n".join(list_recipes()))
    return 0
