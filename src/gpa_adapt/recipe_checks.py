"""Whole-recipe validation: every value and every combination checked once, when a recipe is loaded.

:func:`check_recipe` runs on the resolved, typed recipe (after inheritance and overrides), before a
run folder is written or a model is loaded, so that a recipe that cannot work fails in a second
instead of after an evaluation pass. Each error is a :class:`~gpa_adapt.errors.ConfigError` that
names the full dotted key, the value and what was expected: numbers out of range (negative or NaN
weights and rates), windows shorter than 2 frames, an overlap not smaller than its window, sizes
that are not two positive integers, unknown names (loss terms, baselines, alignments, with the
nearest valid name) and settings that contradict each other (more anchors than frames in a window).
The loss section itself is built once by :class:`~gpa_adapt.losses.GPALoss` (``components=True``),
which checks the terms and their options.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable
from typing import Any

from gpa_adapt.errors import ConfigError
from gpa_adapt.recipe_schema import INIT_MODES, Recipe

__all__ = ["check_recipe"]

_KEEP_ASPECT = "keep_aspect"
_RESIZE_MODES = ("resize", "crop", "pad")


def _fail(key: str, value: Any, expected: str) -> ConfigError:
    return ConfigError(f"recipe key {key}={value!r}: expected {expected}")


def _choice(key: str, value: Any, valid: Iterable[str], what: str = "") -> None:
    """``value`` must be one of ``valid``; the error suggests the nearest valid name."""
    valid = list(valid)
    if value in valid:
        return
    close = difflib.get_close_matches(str(value), [str(v) for v in valid], n=1, cutoff=0.5)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise _fail(key, value, f"{what or 'one of'} {valid}{hint}")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _integer(key: str, value: Any, low: int, what: str) -> None:
    if not _is_int(value) or value < low:
        raise _fail(key, value, what)


def _number(key: str, value: Any, low: float, high: float = math.inf, *, open_low: bool = False) -> None:
    """A finite number in ``[low, high]`` (``(low, high]`` with ``open_low``)."""
    ok = _is_number(value) and (value > low if open_low else value >= low) and value <= high
    if not ok:
        bound = f"> {low}" if open_low else f">= {low}"
        span = bound if high == math.inf else f"{bound} and <= {high}"
        raise _fail(key, value, f"a finite number {span}")


def _size(key: str, value: Any, *, keep_aspect: bool) -> None:
    """``[H, W]`` of two positive integers, None, or (``keep_aspect``) the string ``keep_aspect``."""
    if value is None or (keep_aspect and value == _KEEP_ASPECT):
        return
    others = f", {_KEEP_ASPECT!r}" if keep_aspect else ""
    if isinstance(value, str) and keep_aspect:
        _choice(key, value, [_KEEP_ASPECT], "[H, W] (two positive integers), null or")
    if not (isinstance(value, list | tuple) and len(value) == 2 and all(_is_int(v) and v > 0 for v in value)):
        raise _fail(key, value, f"[H, W]: two positive integers such as [154, 518]{others} or null")


def _check_data(recipe: Recipe) -> None:
    data = recipe.data
    _integer("data.window", data.window, 2, "a window of at least 2 frames")
    _integer("data.step", data.step, 1, "a positive number of frames between window frames")
    if data.stride is not None:
        _integer("data.stride", data.stride, 1, "a positive number of frames between windows, or null")
    _integer("data.batch_size", data.batch_size, 1, "a positive number of windows per batch")
    _integer("data.windows_per_epoch", data.windows_per_epoch, 1, "a positive number of windows")
    _integer("data.num_workers", data.num_workers, 0, "0 (load in the main process) or more workers")
    _size("data.resize", data.resize, keep_aspect=True)
    _choice("data.mode", data.mode, _RESIZE_MODES)
    _integer("data.loss_scale", data.loss_scale, 1, "a positive integer (1: the loss at the network's size)")
    if data.loss_scale > 1 and not isinstance(data.resize, list | tuple):
        raise _fail(
            "data.loss_scale",
            data.loss_scale,
            f"1 unless data.resize is an explicit [H, W] (it is {data.resize!r}): the network's input"
            " size is what the loss resolution is a multiple of",
        )
    from gpa_adapt.data.transforms import WindowAugment

    try:
        WindowAugment.from_config(data.augment)
    except (ConfigError, TypeError) as err:
        raise ConfigError(f"recipe key data.augment: {err}") from None


def _check_eval(recipe: Recipe) -> None:
    section = recipe.eval
    _integer("eval.window", section.window, 2, "a window of at least 2 frames")
    if not _is_int(section.overlap) or not 1 <= section.overlap < section.window:
        raise _fail(
            "eval.overlap",
            section.overlap,
            f"shared frames between windows in [1, eval.window - 1] = [1, {section.window - 1}]",
        )
    _size("eval.resize", section.resize, keep_aspect=False)
    from gpa_adapt.metrics.align import ALIGN_MODES

    _choice("eval.align", section.align, ALIGN_MODES)
    from gpa_adapt.metrics.depth import DEPTH_CROPS, DEPTH_SCALINGS

    _choice("eval.depth_scaling", section.depth_scaling, DEPTH_SCALINGS)
    if section.depth_crop is not None:
        _choice("eval.depth_crop", section.depth_crop, sorted(DEPTH_CROPS), "null or one of")
    _number("eval.depth_max", section.depth_max, 1e-3, open_low=True)
    if section.baselines:
        from gpa_adapt.baselines import list_baselines

        for i, name in enumerate(section.baselines):
            _choice(f"eval.baselines[{i}]", name, list_baselines(), "a baseline of")


def _check_model(recipe: Recipe) -> None:
    _choice("backbone.init", recipe.backbone.init, sorted(INIT_MODES))
    heads = recipe.heads
    _choice("heads.mode", heads.mode, ("gpa", "vggt"))
    _choice("heads.depth_reading", heads.depth_reading, ("auto", "monodepth2", "vggt"))
    _number("heads.min_depth", heads.min_depth, 0.0, open_low=True)
    if not _is_number(heads.max_depth) or heads.max_depth <= heads.min_depth:
        raise _fail("heads.max_depth", heads.max_depth, f"a number > heads.min_depth = {heads.min_depth}")
    _number("heads.focal_range", heads.focal_range, 0.0)
    _number("heads.principal_range", heads.principal_range, 0.0)
    _number("heads.init_fov_deg", heads.init_fov_deg, 0.0, 180.0, open_low=True)


def _check_optim(recipe: Recipe) -> None:
    optim = recipe.optim
    _number("optim.lr", optim.lr, 0.0, open_low=True)
    _number("optim.weight_decay", optim.weight_decay, 0.0)
    if not (isinstance(optim.betas, list | tuple) and len(optim.betas) == 2):
        raise _fail("optim.betas", optim.betas, "two numbers in [0, 1)")
    for i, beta in enumerate(optim.betas):
        if not _is_number(beta) or not 0 <= beta < 1:
            raise _fail(f"optim.betas[{i}]", beta, "a number in [0, 1)")
    _number("optim.eps", optim.eps, 0.0, open_low=True)
    _integer("optim.warmup_steps", optim.warmup_steps, 0, "0 or more steps")
    _number("optim.min_lr_ratio", optim.min_lr_ratio, 0.0, 1.0)
    _number("optim.fresh_lr_scale", optim.fresh_lr_scale, 0.0, open_low=True)
    _integer("optim.fresh_warmup_steps", optim.fresh_warmup_steps, 0, "0 or more steps")
    for i, group in enumerate(optim.groups):
        _number(f"optim.groups[{i}].lr_scale", group.lr_scale, 0.0)
        if group.weight_decay is not None:
            _number(f"optim.groups[{i}].weight_decay", group.weight_decay, 0.0)


def _check_trainer(recipe: Recipe) -> None:
    trainer = recipe.trainer
    if trainer.max_steps is not None and trainer.max_steps != -1:
        _integer("trainer.max_steps", trainer.max_steps, 1, "a positive number of steps, or -1 (no limit)")
    _integer(
        "trainer.checkpoint_every_n_steps",
        trainer.checkpoint_every_n_steps,
        0,
        "0 (only last.ckpt) or a positive number of steps",
    )
    if trainer.precision is not None:
        from gpa_adapt.precision import AUTO, LIGHTNING_PRECISIONS

        _choice("trainer.precision", str(trainer.precision), [AUTO, *LIGHTNING_PRECISIONS])
    if recipe.threads is not None:
        _integer("threads", recipe.threads, 1, "a positive number of CPU threads, or null")


def _check_loss(recipe: Recipe) -> None:
    """Build the loss once (terms, options, weights) and check that its sampling fits ``data.window``."""
    from gpa_adapt.losses import GPALoss

    loss = GPALoss.from_config(dict(recipe.loss) if recipe.loss else None)
    window = recipe.data.window
    try:
        loss.pairs(window)
    except ConfigError as err:
        anchors = loss.sampling.get("anchors")
        key = (
            f"loss.sampling.anchors={list(anchors)}"
            if anchors
            else f"loss.sampling.num_anchors={loss.sampling.get('num_anchors')}"
        )
        raise ConfigError(
            f"recipe keys data.window={window} and {key} contradict each other ({err}): a window of "
            f"{window} frames has at most {window} anchors, numbered 0 to {window - 1}; use fewer "
            "anchors or a longer window"
        ) from None


def check_recipe(recipe: Recipe, *, components: bool = True) -> None:
    """Raise :class:`ConfigError` for the first value or combination of ``recipe`` that cannot work.

    ``components`` also builds the loss (terms, options, weights, sampling against ``data.window``).
    """
    _check_model(recipe)
    _check_optim(recipe)
    _check_data(recipe)
    _check_eval(recipe)
    _check_trainer(recipe)
    if components:
        _check_loss(recipe)
