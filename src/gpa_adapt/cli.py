"""The ``gpa-adapt`` command: fit, validate, predict, eval, export, synth, list-terms, recipes.

A thin argparse front over recipes (:mod:`gpa_adapt.recipe`) and Lightning: the ``trainer:``
section goes straight to ``lightning.Trainer``; Lightning provides progress bars, the CSV logger,
``ModelCheckpoint`` (``last.ckpt``), resuming and strategies (``trainer.strategy=ddp``).
Usage errors exit with status 2 (argparse); bad input (:class:`~gpa_adapt.errors.GPAError`) also
exits with 2 after a one-line message, without a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from gpa_adapt.errors import ConfigError, DataError, GPAError

__all__ = ["evaluate_model", "fit", "main"]

RUN_DIR_ENV = "GPA_ADAPT_RUN_DIR"
_SUMMARY_KEYS = {
    "ate.rmse": "ate_rmse",
    "ate.mean": "ate_mean",
    "rpe_trans.rmse": "rpe_trans_rmse",
    "rpe_trans.mean": "rpe_trans_mean",
    "rpe_rot.rmse": "rpe_rot_rmse",
}


def _is_rank_zero() -> bool:
    """True in the launching process (Lightning's DDP children have ``LOCAL_RANK`` or ``NODE_RANK`` > 0)."""
    return int(os.environ.get("LOCAL_RANK", "0")) == 0 and int(os.environ.get("NODE_RANK", "0")) == 0


def _say(message: str) -> None:
    if _is_rank_zero():
        print(message, flush=True)


# ---------------------------------------------------------------------------------------- evaluation


def evaluate_model(
    model: Any, sequences: Sequence[Any], eval_cfg: Any, plot_dir: Path | None = None, tag: str = "eval"
) -> dict[str, Any]:
    """ATE/RPE of ``model`` on each sequence (with ground truth) and their mean over sequences.

    Returns ``{"sequences": {name: metrics}, "ate_rmse": mean, "rpe_trans_rmse": mean, ...}``; a
    top-down plot per sequence is written to ``plot_dir/<tag>_<name>.png`` when given.
    """
    import torch

    from gpa_adapt.data import open_sequence
    from gpa_adapt.inference import predict_trajectory
    from gpa_adapt.metrics import evaluate_trajectories

    per_sequence: dict[str, Any] = {}
    for spec in sequences:
        sequence = open_sequence(spec)
        if sequence.gt_poses is None:
            raise DataError(
                f"evaluation sequence {getattr(sequence, 'name', spec)!r} has no ground-truth poses"
            )
        trajectory = predict_trajectory(
            model,
            sequence,
            window=eval_cfg.window,
            overlap=eval_cfg.overlap,
            resize=tuple(eval_cfg.resize) if eval_cfg.resize else None,
            progress=False,
        )
        est, gt = torch.as_tensor(trajectory.poses).double(), torch.as_tensor(trajectory.gt_poses).double()
        if not bool(torch.isfinite(est).all()):
            raise DataError(f"the predicted trajectory of {sequence.name!r} ({tag}) has non-finite poses")
        metrics = evaluate_trajectories(gt, est, align=eval_cfg.align, kitti=False)
        per_sequence[sequence.name] = {_SUMMARY_KEYS[k]: metrics[k] for k in _SUMMARY_KEYS} | {
            "num_poses": metrics["num_poses"]
        }
        if plot_dir is not None and eval_cfg.plot:
            _plot(gt, est, plot_dir / f"{tag}_{sequence.name}.png", eval_cfg.align)
    summary: dict[str, Any] = {"sequences": per_sequence}
    for key in _SUMMARY_KEYS.values():
        values = [m[key] for m in per_sequence.values()]
        summary[key] = sum(values) / len(values) if values else None
    return summary


def _plot(gt: Any, est: Any, path: Path, align: str) -> None:
    from gpa_adapt.inference import plot_trajectories_topdown
    from gpa_adapt.metrics import align_trajectory

    path.parent.mkdir(parents=True, exist_ok=True)
    aligned, _ = align_trajectory(est, gt, mode=align)
    plot_trajectories_topdown(gt.numpy(), aligned.numpy(), path, title=path.stem)


# ---------------------------------------------------------------------------------------- fit


def _run_dir(out: str | None, recipe_name: str) -> Path:
    inherited = os.environ.get(RUN_DIR_ENV)
    if inherited:
        return Path(inherited)
    if out:
        path = Path(out)
    else:
        stem = Path(recipe_name).stem.replace("/", "-")
        path = Path("runs") / f"{stem}-{time.strftime('%Y%m%d-%H%M%S')}"
    return path.resolve()


@contextlib.contextmanager
def _environment(name: str, value: str) -> Iterator[None]:
    """Set an environment variable for the duration (DDP children re-executing the command inherit it)."""
    previous = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = previous


def _build_trainer(recipe: Any, run_dir: Path, tensorboard: bool = False) -> Any:
    import lightning as L
    from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint
    from lightning.pytorch.loggers import CSVLogger

    options = dict(recipe.trainer)
    every = int(options.pop("checkpoint_every_n_steps", 0) or 0)
    loggers: list[Any] = [CSVLogger(str(run_dir), name="logs", version="")]
    if tensorboard:
        from lightning.pytorch.loggers import TensorBoardLogger

        loggers.append(TensorBoardLogger(str(run_dir), name="tensorboard", version=""))
    checkpoint = ModelCheckpoint(
        dirpath=str(run_dir / "checkpoints"),
        filename="step{step:06d}",
        auto_insert_metric_name=False,
        save_last=True,
        save_top_k=1,
        every_n_train_steps=every or None,
    )
    callbacks = [checkpoint, LearningRateMonitor(logging_interval="step")]
    if options.get("logger") is False:
        loggers = []
    options.pop("logger", None)
    return L.Trainer(default_root_dir=str(run_dir), logger=loggers or False, callbacks=callbacks, **options)


def fit(
    recipe: Any,
    run_dir: str | os.PathLike[str],
    *,
    resume: bool = False,
    ckpt_path: str | None = None,
    tensorboard: bool = False,
) -> dict[str, Any]:
    """Adapt per ``recipe``; evaluate before/after on ``eval.sequences``; returns ``summary.json``'s content.

    ``RUN_DIR`` receives ``config.yaml`` (resolved recipe), ``checkpoints/`` (``last.ckpt``),
    ``logs/metrics.csv``, ``adapted.safetensors``, ``summary.json`` and the trajectory plots.
    """
    import lightning as L
    import torch

    from gpa_adapt.data import VideoWindowDataModule
    from gpa_adapt.module import GPAModule, _load_network
    from gpa_adapt.recipe import recipe_to_dict, recipe_to_yaml

    run_dir = Path(run_dir)
    last = run_dir / "checkpoints" / "last.ckpt"
    if resume and not last.is_file():
        raise ConfigError(f"--resume: no checkpoint {last} to resume from")
    if not resume and ckpt_path is None and last.is_file() and _is_rank_zero():
        raise ConfigError(f"run folder {run_dir} already has {last}; pass --resume or choose another --out")
    rank_zero = _is_rank_zero()
    if rank_zero:
        run_dir.mkdir(parents=True, exist_ok=True)
        text = recipe_to_yaml(recipe)
        print(text, flush=True)
        (run_dir / "config.yaml").write_text(text)

    if recipe.threads is not None:
        if recipe.threads < 1:
            raise ConfigError(f"threads must be a positive number of CPU threads, got {recipe.threads}")
        torch.set_num_threads(recipe.threads)
    L.seed_everything(recipe.seed, workers=True, verbose=False)
    summary: dict[str, Any] = {"run_dir": str(run_dir), "recipe": recipe_to_dict(recipe)}
    source = recipe.backbone.source
    opened = _SequenceCache()
    eval_sequences = [opened(spec) for spec in recipe.eval.sequences] if rank_zero else []
    if eval_sequences and recipe.eval.before and not resume:
        baseline = GPAModule(
            _with(recipe, heads__mode="vggt"),
            model=_load_network(source, recipe.backbone.strict, recipe.seed),
        )
        summary["before"] = evaluate_model(baseline, eval_sequences, recipe.eval, run_dir, "before")
        _say(_metrics_line("before", summary["before"]))
        del baseline

    module = GPAModule.from_backbone(source, recipe)
    data = VideoWindowDataModule(**opened.data_options(recipe.data))
    trainer = _build_trainer(recipe, run_dir, tensorboard)
    trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
    _say(f"trainable parameters: {trainable:,} of {sum(p.numel() for p in module.parameters()):,}")
    resume_from = "last" if resume else ckpt_path
    trainer.fit(module, datamodule=data, ckpt_path=str(last) if resume_from == "last" else resume_from)
    if not trainer.is_global_zero:
        return summary

    adapted = module.export(run_dir / "adapted.safetensors", overwrite=True)
    summary["checkpoint"] = str(adapted)
    summary["global_step"] = int(trainer.global_step)
    summary["skipped_steps"] = int(module.skipped_steps)
    if eval_sequences:
        summary["after"] = evaluate_model(module, eval_sequences, recipe.eval, run_dir, "after")
        _say(_metrics_line("after", summary["after"]))
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    _say(f"adapted checkpoint: {adapted}\nsummary: {run_dir / 'summary.json'}")
    return summary


class _SequenceCache:
    """Opens each sequence spec once per run (synthetic specs are rendered in memory, so this matters)."""

    def __init__(self) -> None:
        self._opened: dict[str, Any] = {}

    def __call__(self, spec: Any) -> Any:
        from gpa_adapt.data import open_sequence

        if not isinstance(spec, str):
            return open_sequence(spec)
        if spec not in self._opened:
            self._opened[spec] = open_sequence(spec)
        return self._opened[spec]

    def data_options(self, data: dict[str, Any]) -> dict[str, Any]:
        """The ``data:`` section with string specs of each split replaced by opened sequences."""
        options = dict(data)
        if options.get("open_options"):
            return options
        for split in ("train", "val", "predict"):
            specs = options.get(split)
            if isinstance(specs, list | tuple):
                options[split] = [self(spec) for spec in specs]
            elif isinstance(specs, str):
                options[split] = [self(specs)]
        return options


def _metrics_line(tag: str, metrics: dict[str, Any]) -> str:
    return (
        f"[{tag:>6}] ATE rmse {metrics['ate_rmse']:.4f} m   "
        f"RPE trans rmse {metrics['rpe_trans_rmse']:.4f} m   "
        f"RPE rot rmse {metrics['rpe_rot_rmse']:.4f} deg   ({len(metrics['sequences'])} sequence(s))"
    )


def _with(recipe: Any, **changes: Any) -> Any:
    """A copy of ``recipe`` with ``section__key=value`` changes."""
    from gpa_adapt.recipe import load_recipe

    dotted = [f"{k.replace('__', '.')}={v}" for k, v in changes.items()]
    return load_recipe(recipe, dotted, check_components=False)


# ---------------------------------------------------------------------------------------- commands


def _load(args: argparse.Namespace) -> Any:
    from gpa_adapt.recipe import load_recipe

    return load_recipe(args.recipe, args.overrides)


def _cmd_fit(args: argparse.Namespace) -> int:
    if args.resume and not args.out and RUN_DIR_ENV not in os.environ:
        raise ConfigError("--resume needs --out RUN_DIR (the run folder to continue)")
    recipe = _load(args)
    run_dir = _run_dir(args.out, args.recipe)
    with _environment(RUN_DIR_ENV, str(run_dir)):
        fit(recipe, run_dir, resume=args.resume, ckpt_path=args.ckpt_path, tensorboard=args.tensorboard)
    return 0


def _module_for(args: argparse.Namespace) -> Any:
    from gpa_adapt.module import GPAModule, _load_network

    if args.checkpoint:
        return _module_from_checkpoint(Path(args.checkpoint), args.overrides)
    recipe = _load(args)
    return GPAModule(recipe, model=_load_network(recipe.backbone.source, recipe.backbone.strict, recipe.seed))


def _module_from_checkpoint(path: Path, overrides: Sequence[str] = ()) -> Any:
    from gpa_adapt.errors import CheckpointError
    from gpa_adapt.module import GPAModule, read_embedded_recipe
    from gpa_adapt.recipe import load_recipe

    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if path.suffix == ".ckpt":
        module = GPAModule.load_from_checkpoint(str(path), map_location="cpu", weights_only=True)
        if overrides:
            module.recipe = load_recipe(module.recipe, overrides, check_components=False)
        return module
    embedded = read_embedded_recipe(path)
    recipe = load_recipe(embedded if embedded is not None else None, overrides, check_components=False)
    return GPAModule.from_exported(path, recipe)


def _cmd_validate(args: argparse.Namespace) -> int:
    from gpa_adapt.data import VideoWindowDataModule

    recipe = _load(args)
    module = _module_for(args)
    run_dir = Path(args.out) if args.out else Path("runs") / "validate"
    opened = _SequenceCache()
    options = opened.data_options(recipe.data)
    if not options.get("val"):
        options["val"] = options.get("train")  # no validation split: ordered windows of the training data
    trainer = _build_trainer(recipe, run_dir)
    results = trainer.validate(module, datamodule=VideoWindowDataModule(**options))
    if recipe.eval.sequences and _is_rank_zero():
        sequences = [opened(spec) for spec in recipe.eval.sequences]
        _say(_metrics_line("eval", evaluate_model(module, sequences, recipe.eval, run_dir, "validate")))
    _say(json.dumps(results, indent=2, default=float))
    return 0


def _cmd_predict(args: argparse.Namespace) -> int:
    from gpa_adapt.data import open_sequence
    from gpa_adapt.inference import run_prediction

    module = _module_for(args)
    sequence = open_sequence(args.sequence)
    ev = module.recipe.eval
    options: dict[str, Any] = {"window": args.window or ev.window, "overlap": ev.overlap}
    if ev.resize:
        options["resize"] = tuple(ev.resize)
    run_prediction(module, sequence, Path(args.out), **options)
    _say(f"wrote {Path(args.out) / 'poses.txt'}, poses_tum.txt and depth/")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from gpa_adapt.metrics import evaluate_files, format_results_table

    results = evaluate_files(args.gt, args.est, align=args.align, fmt=args.format)
    print(json.dumps(results, indent=2) if args.json else format_results_table(results))
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    module = _module_from_checkpoint(Path(args.checkpoint))
    path = module.export(args.out, overwrite=args.overwrite)
    print(f"wrote {path}")
    return 0


def _parse_size(text: str) -> tuple[int, int]:
    """``"416x128"`` (width x height) -> ``(height, width)``."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"size must look like WIDTHxHEIGHT (e.g. 416x128), got {text!r}"
        ) from None
    if width <= 0 or height <= 0:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return height, width


def _cmd_synth(args: argparse.Namespace) -> int:
    from gpa_adapt.synth import render_sequence, write_kitti

    sequence = render_sequence(args.preset, args.frames, size=args.size, seed=args.seed)
    folder = write_kitti(sequence, Path(args.out), args.name)
    print(f"wrote {folder} (open it with kitti:{folder})")
    return 0


def _cmd_list_terms(args: argparse.Namespace) -> int:
    from gpa_adapt.losses import list_loss_terms

    for name in list_loss_terms():
        print(name)
    return 0


def _cmd_recipes(args: argparse.Namespace) -> int:
    from gpa_adapt.recipe import list_recipes, recipe_to_yaml

    if args.recipe:
        print(recipe_to_yaml(_load(args)), end="")
    else:
        print("\n".join(list_recipes()))
    return 0


def _plan_config(source: Any, preset: str | None) -> Any:
    """The network config a plan is for: a named preset, or the checkpoint's (header only, no weights)."""
    from gpa_adapt.backbone import VGGTConfig
    from gpa_adapt.backbone.checkpoint_files import open_tensor_file, resolve_checkpoint
    from gpa_adapt.backbone.config_inference import infer_config
    from gpa_adapt.backbone.loading import _config_from_metadata, _detect_prefix
    from gpa_adapt.module import _GPA_HEADS, resolve_source

    if preset is None and isinstance(source, str) and source.startswith("preset:"):
        preset = source.split(":", 1)[1]
    if preset is not None:
        return VGGTConfig.preset(preset).with_heads(_GPA_HEADS)
    path = resolve_source(source)
    if not Path(path).exists():
        raise ConfigError(
            f"backbone.source {source!r} does not exist; point it at your checkpoint or plan for a "
            "named architecture with --preset vggt-1b"
        )
    reader = open_tensor_file(resolve_checkpoint(path))
    try:
        config = _config_from_metadata(getattr(reader, "metadata", {}) or {}, str(path))
        if config is None:
            shapes = reader.shapes()
            prefix = _detect_prefix(list(shapes), str(path))
            config = infer_config({k[len(prefix) :]: v for k, v in shapes.items() if k.startswith(prefix)})
    finally:
        reader.close()
    return config.with_heads([h for h in _GPA_HEADS if h in config.heads])


def _cmd_plan(args: argparse.Namespace) -> int:
    from gpa_adapt.plan import plan_memory

    recipe = _load(args)
    data = recipe.data
    size = data.get("resize") or recipe.eval.resize
    if not size:
        raise ConfigError("the recipe sets no data.resize [H, W]; add data.resize=[154,518] to plan")
    plan = plan_memory(
        _plan_config(recipe.backbone.source, args.preset),
        list(recipe.freeze.train),
        frozen=list(recipe.freeze.freeze),
        window=int(data.get("size", recipe.eval.window)),
        image_hw=(int(size[0]), int(size[1])),
        batch_size=int(data.get("batch_size", 1)),
        precision=str(recipe.trainer.get("precision", "32-true")),
        checkpointing=bool(recipe.optim.activation_checkpointing),
    )
    print(plan.format())
    return 0


def _add_recipe_args(parser: argparse.ArgumentParser, required: bool = True) -> None:
    parser.add_argument(
        "--recipe", required=required, help="packaged recipe name (kitti, boreas, demo, ...) or a YAML path"
    )
    parser.add_argument(
        "overrides", nargs="*", metavar="KEY=VALUE", help="recipe overrides, e.g. trainer.max_steps=200"
    )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``gpa-adapt`` (one sub-command per job)."""
    parser = argparse.ArgumentParser(
        prog="gpa-adapt",
        description="Self-supervised post-training of VGGT on unlabeled driving video (GPA-VGGT).",
    )
    from gpa_adapt import __version__

    parser.add_argument("--version", action="version", version=f"gpa-adapt {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "fit", help="adapt a checkpoint self-supervised (evaluates before/after on eval.sequences)"
    )
    _add_recipe_args(p)
    p.add_argument("--out", help="run folder (default runs/<recipe>-<time>)")
    p.add_argument(
        "--resume", action="store_true", help="continue RUN_DIR/checkpoints/last.ckpt (same global step)"
    )
    p.add_argument("--ckpt-path", help="a Lightning checkpoint to continue from (instead of --resume)")
    p.add_argument(
        "--tensorboard", action="store_true", help="also log to TensorBoard (needs tensorboard installed)"
    )
    p.set_defaults(handler=_cmd_fit)

    p = sub.add_parser(
        "validate", help="the self-supervised objective (and eval.sequences metrics) of a model"
    )
    _add_recipe_args(p)
    p.add_argument("--checkpoint", help="evaluate this checkpoint instead of the recipe's backbone")
    p.add_argument("--out", help="folder for logs and plots (default runs/validate)")
    p.set_defaults(handler=_cmd_validate)

    p = sub.add_parser(
        "predict", help="trajectory and depth of a sequence (writes poses.txt, poses_tum.txt, depth/)"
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
    p.set_defaults(handler=_cmd_predict)

    p = sub.add_parser("eval", help="ATE/RPE of an estimated trajectory file against ground truth")
    p.add_argument("--gt", required=True, help="ground-truth trajectory (KITTI or TUM file)")
    p.add_argument("--est", required=True, help="estimated trajectory (KITTI or TUM file)")
    p.add_argument(
        "--align", default="sim3", choices=["sim3", "se3", "scale", "none"], help="alignment (default sim3)"
    )
    p.add_argument("--format", choices=["kitti", "tum"], help="file format of both files (default: detected)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(handler=_cmd_eval)

    p = sub.add_parser("export", help="write a checkpoint as safetensors (recipe embedded) for load_backbone")
    p.add_argument("--checkpoint", required=True, help="Lightning .ckpt (e.g. RUN_DIR/checkpoints/last.ckpt)")
    p.add_argument("--out", required=True, help="destination .safetensors file")
    p.add_argument("--overwrite", action="store_true", help="replace an existing file")
    p.set_defaults(handler=_cmd_export)

    p = sub.add_parser("synth", help="render a synthetic street sequence in the KITTI layout")
    p.add_argument("out", help="dataset root: OUT/sequences/NAME and OUT/poses/NAME.txt are written")
    p.add_argument("--preset", default="clear", help="clear, urban, snow or dusk (default clear)")
    p.add_argument("--frames", type=int, default=100, help="number of frames (default 100)")
    p.add_argument("--size", type=_parse_size, default=(128, 416), help="WIDTHxHEIGHT (default 416x128)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--name", default="00", help="sequence name (default 00)")
    p.set_defaults(handler=_cmd_synth)

    p = sub.add_parser(
        "plan", help="predicted parameter/gradient/optimizer/activation memory of a recipe's training step"
    )
    _add_recipe_args(p)
    p.add_argument(
        "--preset", help="plan for a named architecture (vggt-1b, tiny) instead of backbone.source"
    )
    p.set_defaults(handler=_cmd_plan)

    p = sub.add_parser("list-terms", help="registered loss terms (built-ins and plugins)")
    p.set_defaults(handler=_cmd_list_terms)

    p = sub.add_parser(
        "recipes", help="list packaged recipes, or print one resolved (--recipe R [overrides])"
    )
    _add_recipe_args(p, required=False)
    p.set_defaults(handler=_cmd_recipes)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``gpa-adapt`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except GPAError as err:
        message = " ".join(str(err).split())
        print(f"gpa-adapt {args.command}: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
