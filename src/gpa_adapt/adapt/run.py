"""Whole runs, callable from Python with the same result as the command line: :func:`fit`, :func:`validate`.

``fit`` scores the unadapted network and the baselines on ``eval.sequences``, adapts per recipe with
Lightning, exports the adapted network and scores it again; the run folder then holds everything a
user needs (module docstring of :mod:`gpa_adapt.cli` lists the files). Every input is checked before
the run folder is touched: a bad recipe, a missing sequence or an existing run folder fail first.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.utilities.exceptions import SIGTERMException

from gpa_adapt.adapt.checkpointing import CheckpointOnSigterm
from gpa_adapt.adapt.evaluate import evaluate_baselines, evaluate_model
from gpa_adapt.adapt.module import GPAModule
from gpa_adapt.adapt.network import load_network
from gpa_adapt.adapt.run_folder import RunFolderLock
from gpa_adapt.data import FrameSequence, open_sequence
from gpa_adapt.errors import ConfigError, Interrupted
from gpa_adapt.files import atomic_write_text
from gpa_adapt.interrupts import lightning_stops_on_sigterm
from gpa_adapt.precision import run_precision
from gpa_adapt.recipe import Recipe, load_recipe, recipe_to_dict, recipe_to_yaml
from gpa_adapt.report import write_report

__all__ = [
    "SequenceCache",
    "build_datamodule",
    "build_trainer",
    "fit",
    "is_rank_zero",
    "validate",
]


def is_rank_zero() -> bool:
    """True in the launching process (Lightning's DDP children have ``LOCAL_RANK`` or ``NODE_RANK`` > 0)."""
    return int(os.environ.get("LOCAL_RANK", "0")) == 0 and int(os.environ.get("NODE_RANK", "0")) == 0


class SequenceCache:
    """Opens each sequence spec once per run (synthetic specs are rendered in memory, so this matters)."""

    def __init__(self) -> None:
        self._opened: dict[str, FrameSequence] = {}

    def __call__(self, spec: Any) -> FrameSequence:
        if not isinstance(spec, str):
            return open_sequence(spec)
        if spec not in self._opened:
            self._opened[spec] = open_sequence(spec)
        return self._opened[spec]

    def all(self, specs: Any) -> list[FrameSequence]:
        """Opened sequences of a split (a list of specs)."""
        return [self(spec) for spec in list(specs or [])]


def build_datamodule(recipe: Recipe, opened: SequenceCache, *, val_from_train: bool = False) -> Any:
    """The recipe's ``data`` section as a :class:`~gpa_adapt.data.VideoWindowDataModule`."""
    from gpa_adapt.data import VideoWindowDataModule

    data = recipe.data
    splits = {split: opened.all(getattr(data, split)) for split in ("train", "val", "predict")}
    if val_from_train and not splits["val"]:
        splits["val"] = splits["train"]  # no validation split: ordered windows of the training data
    return VideoWindowDataModule(
        **splits,
        window=data.window,
        step=data.step,
        stride=data.stride,
        resize=data.loaded_size(),
        mode=data.mode,
        batch_size=data.batch_size,
        windows_per_epoch=data.windows_per_epoch,
        augment=data.augment,
        seed=recipe.seed if data.seed is None else data.seed,
        num_workers=data.num_workers,
        pin_memory=data.pin_memory,
        open_options=data.open_options or None,
    )


def _next_log_version(run_dir: Path) -> str:
    """``""`` for a fresh run (``logs/metrics.csv``), ``resume-N`` for the N-th continuation, so the
    rows logged before an interruption are never overwritten."""
    if not (run_dir / "logs" / "metrics.csv").exists():
        return ""
    n = 1
    while (run_dir / "logs" / f"resume-{n}").exists():
        n += 1
    return f"resume-{n}"


def build_trainer(
    recipe: Recipe, run_dir: Path, *, tensorboard: bool = False, callbacks: list | None = None
) -> Any:
    """A ``lightning.Trainer`` for ``recipe``: CSV logs, ``last.ckpt`` (+ every N steps), LR monitor;
    checkpoints are written atomically (:class:`~gpa_adapt.adapt.checkpointing.AtomicCheckpointIO`)."""
    import lightning as L
    from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint
    from lightning.pytorch.loggers import CSVLogger
    from lightning.pytorch.plugins.io import CheckpointIO

    from gpa_adapt.adapt.checkpointing import AtomicCheckpointIO

    section = recipe.trainer
    loggers: list[Any] = []
    if section.logger is not False:
        loggers.append(CSVLogger(str(run_dir), name="logs", version=_next_log_version(run_dir)))
        if tensorboard:
            from lightning.pytorch.loggers import TensorBoardLogger

            loggers.append(TensorBoardLogger(str(run_dir), name="tensorboard", version=""))
    checkpoint = ModelCheckpoint(
        dirpath=str(run_dir / "checkpoints"),
        filename="step{step:06d}",
        auto_insert_metric_name=False,
        save_last=True,
        # last.ckpt only, unless numbered checkpoints are asked for: a copy of the same state doubles
        # every write (11.5 GB each for VGGT-1B)
        save_top_k=1 if section.checkpoint_every_n_steps else 0,
        every_n_train_steps=section.checkpoint_every_n_steps or None,
        enable_version_counter=False,  # last.ckpt is always the latest, never last-v1.ckpt beside it
    )
    monitors = [LearningRateMonitor(logging_interval="step")] if loggers else []
    kwargs = section.trainer_kwargs()
    kwargs["precision"] = run_precision(section)[0]
    plugins = kwargs.pop("plugins", None)
    plugins = list(plugins) if isinstance(plugins, list | tuple) else [plugins] if plugins else []
    if not any(isinstance(p, CheckpointIO) for p in plugins):
        plugins.append(AtomicCheckpointIO())
    return L.Trainer(
        default_root_dir=str(run_dir),
        logger=loggers or False,
        callbacks=[checkpoint, *monitors, *(callbacks or [])],
        plugins=plugins,
        **kwargs,
    )


def _metrics_line(tag: str, metrics: dict[str, Any]) -> str:
    """The trajectory line of a reading, and its depth line when the sequences have depth."""
    line = (
        f"[{tag:>10}] ATE rmse {metrics['ate_rmse']:.4f} m   "
        f"RPE trans rmse {metrics['rpe_trans_rmse']:.4f} m   "
        f"RPE rot rmse {metrics['rpe_rot_rmse']:.4f} deg   ({len(metrics['sequences'])} sequence(s))"
    )
    depth = metrics.get("depth")
    if not depth:
        return line
    return line + (
        f"\n[{tag:>10}] depth AbsRel {depth['abs_rel']:.4f}  SqRel {depth['sq_rel']:.4f}  "
        f"RMSE {depth['rmse']:.4f} m  RMSElog {depth['rmse_log']:.4f}  a1 {depth['a1']:.4f}  "
        f"a2 {depth['a2']:.4f}  a3 {depth['a3']:.4f}  ({depth['frames']} frames, {depth['scaling']} scaling)"
    )


def _baselines(
    sequences: list[FrameSequence], recipe: Recipe
) -> tuple[dict[str, Any], dict[str, dict[str, torch.Tensor]]]:
    """Summaries of ``eval.baselines`` on the sequences, and their trajectories for the plots."""
    summaries, runs = evaluate_baselines(sequences, recipe.eval.baselines, recipe.eval.align)
    poses = {
        name: {seq: torch.as_tensor(run.poses) for seq, run in per_seq.items()}
        for name, per_seq in runs.items()
    }
    return summaries, poses


def _check_run_dir(run_dir: Path, resume: bool, ckpt_path: str | None) -> None:
    last = run_dir / "checkpoints" / "last.ckpt"
    if resume and not last.is_file():
        raise ConfigError(f"--resume: no checkpoint {last} to resume from")
    if not resume and ckpt_path is None and last.is_file() and is_rank_zero():
        RunFolderLock(run_dir).check_free()  # a live fit writing there is the better message
        raise ConfigError(f"run folder {run_dir} already has {last}; pass --resume or choose another --out")
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(f"run folder {run_dir} exists and is not a folder")


def _set_threads(recipe: Recipe) -> None:
    if recipe.threads is not None:
        torch.set_num_threads(recipe.threads)


def fit(
    recipe: Recipe | str | dict[str, Any],
    run_dir: str | os.PathLike[str],
    *,
    resume: bool = False,
    ckpt_path: str | None = None,
    tensorboard: bool = False,
    say: Callable[[str], None] | None = None,
    callbacks: list[Any] | None = None,
) -> dict[str, Any]:
    """Adapt per ``recipe``; score before/after (and the baselines) on ``eval.sequences``.

    Returns what ``RUN_DIR/summary.json`` holds: ``before`` (the unadapted network read with VGGT's
    heads), ``before_gpa`` (read with the GPA heads), ``baselines.<name>``, ``after`` (each with
    ``ate_rmse``, ``rpe_trans_rmse``, ... and per-sequence values), the exported ``checkpoint``,
    ``global_step``, ``skipped_steps`` (non-finite steps, which Lightning still counts) and
    ``effective_steps``. ``say`` receives the progress lines (default: print on rank 0);
    ``callbacks`` are extra Lightning callbacks for the trainer (e.g. a step timer).
    """
    import lightning as L

    recipe = load_recipe(recipe)  # a Recipe built in Python is checked whole too
    say = say or (lambda line: print(line, flush=True) if is_rank_zero() else None)
    run_dir = Path(run_dir)
    _check_run_dir(run_dir, resume, ckpt_path)
    _set_threads(recipe)
    L.seed_everything(recipe.seed, workers=True, verbose=False)
    rank_zero = is_rank_zero()
    opened = SequenceCache()
    eval_sequences = opened.all(recipe.eval.sequences) if rank_zero else []
    data = build_datamodule(recipe, opened)
    data.setup("fit")  # every training sequence opened and checked before the run folder is written

    lock = RunFolderLock(run_dir) if rank_zero else contextlib.nullcontext()
    with lock:
        _check_run_dir(run_dir, resume, ckpt_path)  # again, now that no other fit can write there
        return _fit_in(
            recipe, run_dir, data, eval_sequences, resume, ckpt_path, tensorboard, say, callbacks or []
        )


def _stopped(err: BaseException, run_dir: Path, trainer: Any, trained: bool) -> Interrupted:
    """The :class:`Interrupted` of a fit stopped by SIGTERM, saying how to continue."""
    signum = getattr(err, "signum", signal.SIGTERM)
    name = signal.Signals(signum).name
    last = run_dir / "checkpoints" / "last.ckpt"
    if trainer is None:
        return Interrupted(
            f"stopped by {name} before training; nothing to resume: run the same command again",
            signum=signum,
        )
    step = int(trainer.global_step)
    where = "after training" if trained else f"at step {step}"
    if not last.is_file():
        return Interrupted(f"stopped by {name} {where} before any checkpoint was saved", signum=signum)
    return Interrupted(
        f"stopped by {name} {where}; {last} holds step {step}: continue with the same command and"
        f" --resume --out {run_dir}",
        signum=signum,
        checkpoint=str(last),
        step=step,
    )


def _fit_in(
    recipe: Recipe,
    run_dir: Path,
    data: Any,
    eval_sequences: list[FrameSequence],
    resume: bool,
    ckpt_path: str | None,
    tensorboard: bool,
    say: Callable[[str], None],
    callbacks: list[Any],
) -> dict[str, Any]:
    """The body of :func:`fit`, run while the run folder is locked. A SIGTERM during training stops at
    the end of the running step with ``last.ckpt`` saved; any SIGTERM becomes an :class:`Interrupted`
    that says how to continue."""
    import lightning as L

    trainer = None
    trained = False
    try:
        summary, others = _score_before(recipe, run_dir, eval_sequences, resume, say)
        # the same random state whether or not baselines and "before" ran (they may draw random numbers)
        L.seed_everything(recipe.seed, workers=True, verbose=False)
        module = GPAModule.from_backbone(recipe.backbone.source, recipe)
        last = run_dir / "checkpoints" / "last.ckpt"
        stop = CheckpointOnSigterm(last)
        trainer = build_trainer(recipe, run_dir, tensorboard=tensorboard, callbacks=[stop, *callbacks])
        trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
        say(f"trainable parameters: {trainable:,} of {sum(p.numel() for p in module.parameters()):,}")
        precision, note = run_precision(recipe.trainer)
        summary["precision"] = precision
        if note:
            say(f"precision: {precision} ({note})")
        with lightning_stops_on_sigterm():
            trainer.fit(module, datamodule=data, ckpt_path=str(last) if resume else ckpt_path)
        trained = True
        if not trainer.is_global_zero:
            return summary
        return _score_after(summary, others, module, trainer, recipe, run_dir, eval_sequences, say)
    except (Interrupted, SIGTERMException) as err:
        raise _stopped(err, run_dir, trainer, trained) from None


def _score_before(
    recipe: Recipe,
    run_dir: Path,
    eval_sequences: list[FrameSequence],
    resume: bool,
    say: Callable[[str], None],
) -> tuple[dict[str, Any], dict[str, dict[str, torch.Tensor]]]:
    """``config.yaml``, then the baselines and the unadapted network on ``eval.sequences`` (not on
    ``resume``); returns the summary so far and the baselines' trajectories for the plots."""
    summary: dict[str, Any] = {"run_dir": str(run_dir), "recipe": recipe_to_dict(recipe)}
    if is_rank_zero():
        text = recipe_to_yaml(recipe)
        say(text)
        atomic_write_text(run_dir / "config.yaml", text)
    others: dict[str, dict[str, torch.Tensor]] = {}
    if eval_sequences and not resume:
        if recipe.eval.baselines:
            summary["baselines"], others = _baselines(eval_sequences, recipe)
            for name, result in summary["baselines"].items():
                say(_metrics_line(name, result))
        if recipe.eval.before:
            network = load_network(recipe.backbone.source, strict=recipe.backbone.strict, seed=recipe.seed)
            vggt_reading = load_recipe(recipe, ["heads.mode=vggt"], check_components=False)
            for tag, reading in (("before", vggt_reading), ("before_gpa", recipe)):
                baseline = GPAModule(reading, model=network)
                summary[tag] = evaluate_model(
                    baseline, eval_sequences, recipe.eval, plot_dir=run_dir, tag=tag
                )
                say(_metrics_line(tag, summary[tag]))
            del network, baseline
    return summary, others


def _score_after(
    summary: dict[str, Any],
    others: dict[str, dict[str, torch.Tensor]],
    module: GPAModule,
    trainer: Any,
    recipe: Recipe,
    run_dir: Path,
    eval_sequences: list[FrameSequence],
    say: Callable[[str], None],
) -> dict[str, Any]:
    """Export the adapted network, score it and write ``summary.json`` (rank 0)."""
    adapted = module.export(run_dir / "adapted.safetensors", overwrite=True)
    summary["checkpoint"] = str(adapted)
    summary["global_step"] = int(trainer.global_step)
    summary["skipped_steps"] = int(module.skipped_steps)
    summary["effective_steps"] = int(trainer.global_step) - int(module.skipped_steps)
    if eval_sequences:
        summary["after"] = evaluate_model(
            module, eval_sequences, recipe.eval, plot_dir=run_dir, tag="after", others=others
        )
        say(_metrics_line("after", summary["after"]))
    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2, default=str) + "\n")
    report = write_report(run_dir, json.loads((run_dir / "summary.json").read_text()))
    say(f"adapted checkpoint: {adapted}\nsummary: {run_dir / 'summary.json'}\nreport: {report}")
    return summary


def validate(
    recipe: Recipe | str | dict[str, Any],
    module: GPAModule | None = None,
    *,
    run_dir: str | os.PathLike[str] = "runs/validate",
    say: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """The self-supervised objective on the validation windows (the training data when there is no
    ``data.val``) and the metrics of ``eval.sequences`` with the baselines, for ``module`` (default:
    the recipe's backbone as it is). Returns ``{"objective": {...}, "eval": {...}, "baselines": {...}}``,
    also written to ``run_dir/summary.json`` with ``report.html`` beside it."""
    recipe = load_recipe(recipe)  # a Recipe built in Python is checked whole too
    say = say or (lambda line: print(line, flush=True) if is_rank_zero() else None)
    _set_threads(recipe)
    if module is None:
        network = load_network(recipe.backbone.source, strict=recipe.backbone.strict, seed=recipe.seed)
        module = GPAModule(recipe, model=network)
    run_dir = Path(run_dir)
    opened = SequenceCache()
    data = build_datamodule(recipe, opened, val_from_train=True)
    trainer = build_trainer(recipe, run_dir)
    results: dict[str, Any] = {"objective": trainer.validate(module, datamodule=data)}
    if recipe.eval.sequences and is_rank_zero():
        sequences = opened.all(recipe.eval.sequences)
        others: dict[str, dict[str, torch.Tensor]] = {}
        if recipe.eval.baselines:
            results["baselines"], others = _baselines(sequences, recipe)
            for name, result in results["baselines"].items():
                say(_metrics_line(name, result))
        results["eval"] = evaluate_model(
            module, sequences, module.recipe.eval, plot_dir=run_dir, tag="validate", others=others
        )
        say(_metrics_line("eval", results["eval"]))
    if is_rank_zero():
        summary = {"run_dir": str(run_dir), "recipe": recipe_to_dict(module.recipe), **results}
        atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2, default=float) + "\n")
        write_report(run_dir, json.loads((run_dir / "summary.json").read_text()))
    return results
