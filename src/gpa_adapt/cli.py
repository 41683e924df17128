"""The ``gpa-adapt`` command: argument parsing and one library call per command.

``fit`` -> :func:`gpa_adapt.adapt.fit` (writes ``RUN/config.yaml``, ``logs/metrics.csv``,
``checkpoints/last.ckpt``, ``adapted.safetensors``, ``summary.json``, trajectory plots);
``validate`` -> :func:`gpa_adapt.adapt.validate`; ``predict`` -> :func:`gpa_adapt.inference.run_prediction`;
``eval`` -> :func:`gpa_adapt.metrics.evaluate_files` (``--baseline``:
:func:`gpa_adapt.baselines.evaluate_baseline`); ``export`` -> :func:`gpa_adapt.adapt.load_module`
+ ``export``; ``plan`` -> :mod:`gpa_adapt.plan`; ``synth`` -> :func:`gpa_adapt.synth.render_sequence`.
Usage errors exit with status 2 (argparse); bad input (:class:`~gpa_adapt.errors.GPAError`) also exits
with 2 after a one-line message, without a traceback; a write that fails for lack of space or a
file-size limit (:class:`~gpa_adapt.errors.OutputError`) with 1; a command stopped by SIGTERM with
128 + 15 = 143 after saying what it left (``fit``: the checkpoint ``--resume`` continues from).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from gpa_adapt.errors import ConfigError, GPAError, Interrupted, OutputError

__all__ = ["build_parser", "main"]

SYNTH_ROUTES = ("mixed", "straight", "curves", "junctions", "hills", "loop")
"""``gpa_adapt.synth.ROUTES``, spelled out so that ``--help`` does not import the renderer (tested equal)."""

RUN_DIR_ENV = "GPA_ADAPT_RUN_DIR"
"""Lightning's DDP children re-execute the command; they inherit the run folder through it."""


def _say(message: str) -> None:
    if int(os.environ.get("LOCAL_RANK", "0")) == 0 and int(os.environ.get("NODE_RANK", "0")) == 0:
        print(message, flush=True)


def _recipe(args: argparse.Namespace) -> Any:
    from gpa_adapt.recipe import load_recipe

    return load_recipe(args.recipe, args.overrides)


def _module(args: argparse.Namespace) -> Any:
    """The module of ``--checkpoint`` (exported or ``.ckpt``), else the recipe's backbone as it is."""
    from gpa_adapt.adapt import GPAModule, load_module, load_network

    if getattr(args, "checkpoint", None):
        return load_module(args.checkpoint, args.overrides)
    recipe = _recipe(args)
    return GPAModule(recipe, model=load_network(recipe.backbone.source, strict=recipe.backbone.strict))


def _cmd_fit(args: argparse.Namespace) -> int:
    from gpa_adapt.adapt import fit

    if args.resume and not args.out and RUN_DIR_ENV not in os.environ:
        raise ConfigError("--resume needs --out RUN_DIR (the run folder to continue)")
    recipe = _recipe(args)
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


def _cmd_validate(args: argparse.Namespace) -> int:
    from gpa_adapt.adapt import validate

    results = validate(_recipe(args), _module(args), run_dir=args.out or "runs/validate", say=_say)
    _say(json.dumps(results["objective"], indent=2, default=float))
    return 0


def _cmd_predict(args: argparse.Namespace) -> int:
    from gpa_adapt.data import open_sequence
    from gpa_adapt.inference import run_prediction

    module = _module(args)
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
    _say(f"wrote {out / 'poses.txt'}, poses_tum.txt, depth/{extra}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from gpa_adapt.metrics import evaluate_files, format_results_table

    if args.baseline:
        if not args.sequence:
            raise ConfigError("--baseline needs --sequence S (the frames the baseline runs on)")
        from gpa_adapt.baselines import evaluate_baseline

        results = evaluate_baseline(args.baseline, args.sequence, args.gt, align=args.align, fmt=args.format)
    else:
        if not args.est:
            raise ConfigError("eval needs --est EST (a trajectory file) or --baseline NAME --sequence S")
        results = evaluate_files(args.gt, args.est, align=args.align, fmt=args.format)
    print(json.dumps(results, indent=2) if args.json else format_results_table(results))
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from gpa_adapt.adapt import load_module

    path = load_module(args.checkpoint).export(args.out, overwrite=args.overwrite)
    print(f"wrote {path}")
    return 0


def _cmd_plan(args: argparse.Namespace) -> int:
    if args.inference:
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
    if not args.recipe:
        raise ConfigError("plan needs --recipe R (a training step) or --inference (a no-grad window)")
    from gpa_adapt.plan import plan_recipe

    print(plan_recipe(_recipe(args), preset=args.preset).format())
    return 0


def _cmd_synth(args: argparse.Namespace) -> int:
    from gpa_adapt.synth import render_sequence, write_kitti

    sequence = render_sequence(args.preset, args.frames, size=args.size, seed=args.seed, route=args.route)
    folder = write_kitti(sequence, Path(args.out), args.name)
    print(f"wrote {folder} (open it with kitti:{folder})")
    return 0


def _cmd_list_terms(args: argparse.Namespace) -> int:
    from gpa_adapt.losses import list_loss_terms

    print("\n".join(list_loss_terms()))
    return 0


def _cmd_recipes(args: argparse.Namespace) -> int:
    from gpa_adapt.recipe import list_recipes, recipe_to_yaml

    if args.recipe:
        print(recipe_to_yaml(_recipe(args)), end="")
    else:
        print("\n".join(list_recipes()))
    return 0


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


def _recipe_args(parser: argparse.ArgumentParser, required: bool = True) -> None:
    parser.add_argument(
        "--recipe", required=required, help="packaged recipe (kitti, boreas, demo, ...) or a YAML path"
    )
    parser.add_argument(
        "overrides", nargs="*", metavar="KEY=VALUE", help="recipe overrides, e.g. trainer.max_steps=200"
    )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``gpa-adapt`` (one sub-command per job)."""
    from gpa_adapt import __version__

    parser = argparse.ArgumentParser(
        prog="gpa-adapt",
        description="Self-supervised post-training of VGGT on unlabeled driving video (GPA-VGGT).",
    )
    parser.add_argument("--version", action="version", version=f"gpa-adapt {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("fit", help="adapt a checkpoint self-supervised (scores before/after and baselines)")
    _recipe_args(p)
    p.add_argument("--out", help="run folder (default runs/<recipe>-<time>)")
    p.add_argument(
        "--resume", action="store_true", help="continue RUN/checkpoints/last.ckpt (same global step)"
    )
    p.add_argument("--ckpt-path", help="a Lightning checkpoint to continue from (instead of --resume)")
    p.add_argument("--tensorboard", action="store_true", help="also log to TensorBoard (needs tensorboard)")
    p.set_defaults(handler=_cmd_fit)

    p = sub.add_parser("validate", help="the self-supervised objective and eval.sequences metrics of a model")
    _recipe_args(p)
    p.add_argument("--checkpoint", help="evaluate this checkpoint instead of the recipe's backbone")
    p.add_argument("--out", help="folder for logs and plots (default runs/validate)")
    p.set_defaults(handler=_cmd_validate)

    p = sub.add_parser(
        "predict", help="trajectory and depth of a sequence (poses.txt, poses_tum.txt, depth/)"
    )
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="exported .safetensors or Lightning .ckpt")
    source.add_argument("--recipe", help="use the recipe's backbone as it is")
    p.add_argument(
        "overrides", nargs="*", metavar="KEY=VALUE", help="recipe overrides (heads.mode=vggt, ...)"
    )
    p.add_argument(
        "--sequence", required=True, help="sequence path or spec (kitti:/data/07, synth:urban?frames=40)"
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--window", type=int, help="frames per window (default: the recipe's eval.window)")
    p.add_argument(
        "--overwrite", action="store_true", help="replace the prediction files of a non-empty --out"
    )
    p.add_argument(
        "--optimize", action="store_true", help="fuse overlapping windows in a Sim(3) pose graph (no loops)"
    )
    p.add_argument(
        "--loop-closure",
        action="store_true",
        help="pose graph with loop closure (detected, verified, robust); writes loops.txt",
    )
    p.set_defaults(handler=_cmd_predict)

    p = sub.add_parser("eval", help="ATE/RPE of a trajectory file (or of a baseline) against ground truth")
    p.add_argument("--gt", required=True, help="ground-truth trajectory (KITTI or TUM file)")
    p.add_argument("--est", help="estimated trajectory (KITTI or TUM file)")
    p.add_argument(
        "--baseline", help="score a baseline instead: constant_velocity or opencv_vo (needs --sequence)"
    )
    p.add_argument("--sequence", help="the sequence a --baseline runs on")
    p.add_argument(
        "--align", default="sim3", choices=["sim3", "se3", "scale", "none"], help="alignment (default sim3)"
    )
    p.add_argument("--format", choices=["kitti", "tum"], help="file format of both files (default: detected)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(handler=_cmd_eval)

    p = sub.add_parser("export", help="write a checkpoint as safetensors (recipe embedded) for load_backbone")
    p.add_argument("--checkpoint", required=True, help="Lightning .ckpt (e.g. RUN/checkpoints/last.ckpt)")
    p.add_argument("--out", required=True, help="destination .safetensors file")
    p.add_argument("--overwrite", action="store_true", help="replace an existing file")
    p.set_defaults(handler=_cmd_export)

    p = sub.add_parser("synth", help="render a synthetic street sequence in the KITTI layout")
    p.add_argument("out", help="dataset root: OUT/sequences/NAME and OUT/poses/NAME.txt are written")
    p.add_argument("--preset", default="clear", help="clear, urban, snow or dusk (default clear)")
    p.add_argument(
        "--route",
        default="mixed",
        choices=SYNTH_ROUTES,
        help="route of the drive (default mixed)",
    )
    p.add_argument("--frames", type=int, default=100, help="number of frames (default 100)")
    p.add_argument("--size", type=parse_size, default=(128, 416), help="HEIGHTxWIDTH (default 128x416)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--name", default="00", help="sequence name (default 00)")
    p.set_defaults(handler=_cmd_synth)

    p = sub.add_parser("plan", help="predicted memory of a recipe's training step or of inference")
    _recipe_args(p, required=False)
    p.add_argument(
        "--preset",
        help="plan for a named architecture (vggt-1b, tiny) instead of backbone.source "
        "(--inference: default vggt-1b)",
    )
    p.add_argument("--inference", action="store_true", help="plan one no-grad inference window instead")
    p.add_argument("--window", type=int, help="--inference: frames per window")
    p.add_argument(
        "--max-window", action="store_true", help="--inference: print the longest window that fits --memory"
    )
    p.add_argument("--memory", help="--inference --max-window: budget such as 80GiB, 24GB or 512MiB")
    p.add_argument(
        "--size", type=parse_size, default=(154, 518), help="--inference: HEIGHTxWIDTH (default 154x518)"
    )
    p.add_argument(
        "--precision", default="bf16", help="--inference: bf16 (bf16-mixed autocast, default) or fp32"
    )
    p.add_argument(
        "--heads",
        default="camera,depth",
        help="--inference: comma-separated heads (default camera,depth; 'none' for the aggregator only)",
    )
    p.add_argument(
        "--all-layers",
        action="store_true",
        help="--inference: plan keeping every aggregator layer (the path before the lean one)",
    )
    p.set_defaults(handler=_cmd_plan)

    p = sub.add_parser("list-terms", help="registered loss terms (built-ins and plugins)")
    p.set_defaults(handler=_cmd_list_terms)

    p = sub.add_parser(
        "recipes", help="list packaged recipes, or print one resolved (--recipe R [overrides])"
    )
    _recipe_args(p, required=False)
    p.set_defaults(handler=_cmd_recipes)
    return parser


class _OneLine(logging.Formatter):
    """``gpa-adapt COMMAND: warning: ...`` on one line (load reports span several)."""

    def __init__(self, command: str) -> None:
        super().__init__()
        self.command = command

    def format(self, record: logging.LogRecord) -> str:
        message = " ".join(record.getMessage().split())
        return f"gpa-adapt {self.command}: {record.levelname.lower()}: {message}"


@contextlib.contextmanager
def _warnings_to_stderr(command: str) -> Iterator[None]:
    """gpa-adapt's log warnings (tolerated checkpoint keys, stale locks, cut videos) go to stderr."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setLevel(logging.WARNING)
    handler.setFormatter(_OneLine(command))
    package = logging.getLogger("gpa_adapt")
    package.addHandler(handler)
    try:
        yield
    finally:
        package.removeHandler(handler)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``gpa-adapt`` console script; returns the exit status."""
    from gpa_adapt.interrupts import raise_on_sigterm

    args = build_parser().parse_args(argv)
    try:
        with raise_on_sigterm(), _warnings_to_stderr(args.command):
            return int(args.handler(args) or 0)
    except GPAError as err:
        message = " ".join(str(err).split())
        print(f"gpa-adapt {args.command}: error: {message}", file=sys.stderr)
        return 1 if isinstance(err, OutputError) else 2
    except Interrupted as stop:
        print(f"gpa-adapt {args.command}: {' '.join(str(stop).split())}", file=sys.stderr)
        return 128 + stop.signum


if __name__ == "__main__":
    sys.exit(main())
