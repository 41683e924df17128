"""What the commands share: arguments as data, the recipe and model named on the command line, output.

A command module holds ``HELP`` (one line for ``gpa-adapt --help``), ``ARGUMENTS`` (a tuple of
:func:`arg` and :class:`OneOf`, added to its sub-parser in order by :func:`add_arguments`) and
``run(args) -> int`` (one library call).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "Arg",
    "OneOf",
    "add_arguments",
    "arg",
    "model_from_args",
    "parse_size",
    "recipe_arguments",
    "recipe_from_args",
    "say",
    "warnings_to_stderr",
]


@dataclass(frozen=True)
class Arg:
    """One ``parser.add_argument(*flags, **options)``."""

    flags: tuple[str, ...]
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class OneOf:
    """A mutually exclusive group of arguments (``required``: exactly one must be given)."""

    arguments: tuple[Arg, ...]
    required: bool = False


def arg(*flags: str, **options: Any) -> Arg:
    """An argument definition: the flags and keywords of ``argparse``'s ``add_argument``."""
    return Arg(flags, options)


def add_arguments(parser: argparse.ArgumentParser, arguments: Iterable[Arg | OneOf]) -> None:
    """Add argument definitions to ``parser`` in order."""
    for item in arguments:
        if isinstance(item, OneOf):
            group = parser.add_mutually_exclusive_group(required=item.required)
            for member in item.arguments:
                group.add_argument(*member.flags, **member.options)
        else:
            parser.add_argument(*item.flags, **item.options)


def recipe_arguments(required: bool = True) -> tuple[Arg, ...]:
    """``--recipe R`` and the trailing ``KEY=VALUE`` overrides."""
    return (
        arg("--recipe", required=required, help="packaged recipe (kitti, boreas, demo, ...) or a YAML path"),
        arg("overrides", nargs="*", metavar="KEY=VALUE", help="recipe overrides, e.g. trainer.max_steps=200"),
    )


def parse_size(text: str) -> tuple[int, int]:
    """``"128x416"`` (height x width, the project's one size convention) -> ``(128, 416)``."""
    try:
        height, width = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"size must look like HEIGHTxWIDTH (e.g. 128x416), got {text!r}"
        ) from None
    if height <= 0 or width <= 0:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return height, width


def say(message: str) -> None:
    """Print on the first process only (Lightning's DDP children re-run the command)."""
    if int(os.environ.get("LOCAL_RANK", "0")) == 0 and int(os.environ.get("NODE_RANK", "0")) == 0:
        print(message, flush=True)


def recipe_from_args(args: argparse.Namespace) -> Any:
    """The resolved recipe of ``--recipe`` with the command line's overrides."""
    from gpa_adapt.recipe import load_recipe

    return load_recipe(args.recipe, args.overrides)


def model_from_args(args: argparse.Namespace) -> Any:
    """The module of ``--checkpoint`` (exported or ``.ckpt``), else the recipe's backbone as it is."""
    from gpa_adapt.adapt import GPAModule, load_module, load_network

    if getattr(args, "checkpoint", None):
        return load_module(args.checkpoint, args.overrides)
    recipe = recipe_from_args(args)
    return GPAModule(recipe, model=load_network(recipe.backbone.source, strict=recipe.backbone.strict))


class _OneLine(logging.Formatter):
    """``gpa-adapt COMMAND: warning: ...`` on one line (load reports span several)."""

    def __init__(self, command: str) -> None:
        super().__init__()
        self.command = command

    def format(self, record: logging.LogRecord) -> str:
        message = " ".join(record.getMessage().split())
        return f"gpa-adapt {self.command}: {record.levelname.lower()}: {message}"


@contextlib.contextmanager
def warnings_to_stderr(command: str) -> Iterator[None]:
    """gpa-adapt's log warnings (tolerated checkpoint keys, stale locks, cut videos) go to stderr, one
    line each, while the block runs."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setLevel(logging.WARNING)
    handler.setFormatter(_OneLine(command))
    package = logging.getLogger("gpa_adapt")
    package.addHandler(handler)
    try:
        yield
    finally:
        package.removeHandler(handler)
