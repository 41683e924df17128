"""The ``gpa-adapt`` command: the sub-parsers, built from each command's argument data, and ``main``.

``fit`` -> :func:`gpa_adapt.adapt.fit` (writes ``RUN/config.yaml``, ``logs/metrics.csv``,
``checkpoints/last.ckpt``, ``adapted.safetensors``, ``summary.json``, ``report.html``, plots);
``validate`` -> :func:`gpa_adapt.adapt.validate`; ``predict`` -> :func:`gpa_adapt.inference.run_prediction`;
``eval`` -> :func:`gpa_adapt.metrics.evaluate_files` (``--baseline``:
:func:`gpa_adapt.baselines.evaluate_baseline`); ``export`` -> :func:`gpa_adapt.adapt.load_module`
+ ``export``; ``plan`` -> :mod:`gpa_adapt.plan`; ``synth`` -> :func:`gpa_adapt.synth.render_sequence`.
Each command is one module of :mod:`gpa_adapt.commands` (``HELP``, ``ARGUMENTS``, ``run``).
Exit status: 0 done; 2 a usage error (argparse) or bad input (:class:`~gpa_adapt.errors.GPAError`,
one line naming the file, key or value, no traceback); 1 a write that failed for lack of space, a
quota or a file-size limit (:class:`~gpa_adapt.errors.OutputError`: one line naming the path, the
earlier file unchanged); 128 + 15 = 143 stopped by SIGTERM (:class:`~gpa_adapt.errors.Interrupted`:
one line saying what is left, for ``fit`` the checkpoint that ``--resume`` continues from).
gpa-adapt's own warnings are printed as ``gpa-adapt COMMAND: warning: ...`` lines.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from types import ModuleType

from gpa_adapt.commands import evaluate, export, fit, list_terms, plan, predict, recipes, synth, validate
from gpa_adapt.commands.common import add_arguments, warnings_to_stderr
from gpa_adapt.errors import GPAError, Interrupted, OutputError
from gpa_adapt.files import resource_failure
from gpa_adapt.interrupts import raise_on_sigterm

__all__ = ["COMMANDS", "build_parser", "main"]

COMMANDS: dict[str, ModuleType] = {
    "fit": fit,
    "validate": validate,
    "predict": predict,
    "eval": evaluate,
    "export": export,
    "synth": synth,
    "plan": plan,
    "list-terms": list_terms,
    "recipes": recipes,
}
"""Sub-command name -> its module, in the order ``gpa-adapt --help`` lists them."""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``gpa-adapt`` (one sub-command per job)."""
    from gpa_adapt import __version__

    parser = argparse.ArgumentParser(
        prog="gpa-adapt",
        description="Self-supervised post-training of VGGT on unlabeled driving video (GPA-VGGT).",
    )
    parser.add_argument("--version", action="version", version=f"gpa-adapt {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, command in COMMANDS.items():
        add_arguments(sub.add_parser(name, help=command.HELP), command.ARGUMENTS)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``gpa-adapt`` console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        with raise_on_sigterm(), warnings_to_stderr(args.command):
            return int(COMMANDS[args.command].run(args) or 0)
    except GPAError as err:
        message = " ".join(str(err).split())
        print(f"gpa-adapt {args.command}: error: {message}", file=sys.stderr)
        return 1 if isinstance(err, OutputError) else 2
    except Interrupted as stop:
        print(f"gpa-adapt {args.command}: {' '.join(str(stop).split())}", file=sys.stderr)
        return 128 + stop.signum
    except Exception as err:  # a full disk met by a writer other than gpa-adapt's (Lightning's logs)
        cause = resource_failure(err)
        if cause is None:
            raise
        where = f" {cause.filename}" if cause.filename else ""
        print(f"gpa-adapt {args.command}: error: cannot write{where}: {cause.strerror}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
