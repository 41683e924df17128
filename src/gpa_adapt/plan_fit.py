"""The plan of a recipe's training step, and the largest window and size that fit a memory budget.

:func:`plan_recipe` reads everything a run would from the recipe (network, trainable set, optimizer
groups, window, size, checkpointing, device and the precision ``auto`` resolves to) and calls
:func:`gpa_adapt.plan.plan_memory`. :func:`largest_window` and :func:`budget_report` answer
``gpa-adapt plan --recipe R --memory 24GiB``: the longest ``data.window`` that fits at the recipe's
size and at other heights of its width, and what other freeze / checkpointing settings would fit.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

from gpa_adapt.backbone.config import VGGTConfig
from gpa_adapt.errors import ConfigError
from gpa_adapt.plan import PRECISIONS, LossShape, MemoryPlan, parameter_table, plan_memory
from gpa_adapt.recipe import Recipe

__all__ = [
    "budget_report",
    "largest_window",
    "plan_recipe",
    "recipe_device",
    "recipe_loss_shape",
    "recipe_network_config",
    "recipe_reverse_pass",
]


def recipe_network_config(
    recipe: Recipe, preset: str | None = None, config: VGGTConfig | None = None
) -> VGGTConfig:
    """The camera + depth network a recipe trains: ``config``, the named ``preset`` (``vggt-1b``,
    ``tiny``) or the config in ``backbone.source``'s checkpoint header (no weights are read)."""
    from gpa_adapt.adapt.network import GPA_HEADS, resolve_source
    from gpa_adapt.backbone import read_checkpoint_config

    if config is not None:
        return config.with_heads([h for h in GPA_HEADS if h in config.heads])
    source = recipe.backbone.source
    if preset is None and isinstance(source, str) and source.startswith("preset:"):
        preset = source.split(":", 1)[1]
    if preset is not None:
        return VGGTConfig.preset(preset).with_heads(GPA_HEADS)
    path = resolve_source(source)
    if not Path(path).exists():
        raise ConfigError(
            f"backbone.source {source!r} does not exist; point it at your checkpoint or plan for a "
            "named architecture with --preset vggt-1b"
        )
    config = read_checkpoint_config(path)
    return config.with_heads([h for h in GPA_HEADS if h in config.heads])


def recipe_device(recipe: Recipe, device: str | None = None) -> tuple[str, tuple[str, ...]]:
    """The device a recipe's plan is for: ``device``, else ``trainer.accelerator``, else a GPU."""
    if device is not None:
        return device, ()
    accelerator = str(recipe.trainer.accelerator or "auto").lower()
    if accelerator in ("cpu", "cuda", "gpu"):
        return ("cpu" if accelerator == "cpu" else "cuda"), ()
    return "cuda", ("trainer.accelerator is not set: planned for a GPU (--device cpu plans this CPU)",)


def plan_recipe(
    recipe: Recipe,
    *,
    preset: str | None = None,
    device: str | None = None,
    config: VGGTConfig | None = None,
    window: int | None = None,
    image_hw: tuple[int, int] | None = None,
) -> MemoryPlan:
    """:func:`plan_memory` of a recipe's training step: its trainable set, optimizer groups, window,
    size, checkpointing and the precision it runs in on ``device`` (:func:`recipe_device`).

    ``trainer.precision: auto`` is resolved as a run resolves it (:mod:`gpa_adapt.precision`): for a
    GPU, bf16-mixed; for a CPU, what this machine's CPU would run. ``window`` and ``image_hw``
    replace the recipe's ``data.window`` and size (the budget search of :mod:`gpa_adapt.plan_budget`).
    """
    from gpa_adapt.precision import resolve_precision

    config = recipe_network_config(recipe, preset, config)
    size = recipe.data.resize if isinstance(recipe.data.resize, list | tuple) else recipe.eval.resize
    size = image_hw or size
    if not size:
        raise ConfigError("the recipe sets no data.resize [H, W]; add data.resize=[154,518] to plan")
    device, notes = recipe_device(recipe, device)
    precision, why = resolve_precision(recipe.trainer.precision, device)
    if why:
        notes = (*notes, f"trainer.precision={why}")
    if precision not in PRECISIONS:
        raise ConfigError(
            f"plan: trainer.precision={precision!r} is not modelled; it plans {list(PRECISIONS)}"
        )
    groups = _optimizer_groups(recipe, config)
    window = int(window or recipe.data.window)
    return plan_memory(
        config,
        list(recipe.freeze.train),
        frozen=list(recipe.freeze.freeze),
        window=window,
        image_hw=(int(size[0]), int(size[1])),
        batch_size=int(recipe.data.batch_size),
        precision=precision,
        checkpointing=bool(recipe.optim.activation_checkpointing),
        device=device,
        optimizer_groups=groups,
        notes=notes,
        loss=recipe_loss_shape(recipe, window),
        reverse_pass=recipe_reverse_pass(recipe),
        loss_hw=(int(size[0]) * recipe.data.loss_scale, int(size[1]) * recipe.data.loss_scale),
    )


def recipe_reverse_pass(recipe: Recipe) -> bool:
    """Whether the recipe's loss runs the network a second time, on the time-reversed window."""
    return _reverse_pass(json.dumps(recipe.loss if recipe.loss else None, sort_keys=True, default=str))


@functools.lru_cache(maxsize=64)
def _reverse_pass(loss_json: str) -> bool:
    from gpa_adapt.losses import GPALoss

    return "poses_reverse" in GPALoss.from_config(json.loads(loss_json)).requires


def recipe_loss_shape(recipe: Recipe, window: int) -> LossShape:
    """The pairs of the recipe's loss on a window of ``window`` frames (anchors capped at the window,
    as a shorter window needs; :func:`budget_report` says so)."""
    return _loss_shape(json.dumps(recipe.loss if recipe.loss else None, sort_keys=True, default=str), window)


@functools.lru_cache(maxsize=256)
def _loss_shape(loss_json: str, window: int) -> LossShape:
    from gpa_adapt.losses import GPALoss
    from gpa_adapt.losses.sampling import sample_pairs

    loss = GPALoss.from_config(json.loads(loss_json))
    sampling = dict(loss.sampling)
    if sampling.get("num_anchors") and not sampling.get("anchors"):
        sampling["num_anchors"] = min(int(sampling["num_anchors"]), window)
    return LossShape.of(sample_pairs(window, **sampling), levels=1 + len(loss.blur_sigmas))


_HEIGHTS = (518, 392, 294, 224, 154)  # multiples of 14 at VGGT's width of 518
_WINDOW_CAP = 1 << 14
_ALTERNATIVES = (
    ("optim.activation_checkpointing=true", ["optim.activation_checkpointing=true"]),
    (
        "freeze.train=[aggregator.global_blocks.*,camera_head,depth_head]",
        ["freeze.train=[aggregator.global_blocks.*,camera_head,depth_head]", "freeze.freeze=[]"],
    ),
    ("freeze.train=[camera_head,depth_head]", ["freeze.train=[camera_head,depth_head]", "freeze.freeze=[]"]),
)


def _optimizer_groups(recipe: Recipe, config: VGGTConfig) -> list[list[str]]:
    """The parameter names of each optimizer group a run of ``recipe`` builds (cached)."""
    key = json.dumps(
        {
            "config": config.to_dict(),
            "freeze": dataclasses.asdict(recipe.freeze),
            "optim": dataclasses.asdict(recipe.optim),
            "init": recipe.backbone.init,
            "reinit": recipe.backbone.reinit,
        },
        sort_keys=True,
    )
    return [list(group) for group in _groups_of(key)]


@functools.lru_cache(maxsize=64)
def _groups_of(key: str) -> tuple[tuple[str, ...], ...]:
    from gpa_adapt.adapt.optim import group_parameter_names
    from gpa_adapt.adapt.params import match_parameters, trainable_parameters
    from gpa_adapt.recipe import INIT_MODES, OptimSection, ParamGroupSection

    spec = json.loads(key)
    names = list(parameter_table(VGGTConfig.from_dict(spec["config"])))
    trainable = trainable_parameters(names, spec["freeze"]["train"], spec["freeze"]["freeze"])
    reinit = INIT_MODES[spec["init"]] if spec["reinit"] is None else spec["reinit"]
    fresh = match_parameters(names, list(reinit), "backbone.reinit") if reinit else set()
    optim = OptimSection(
        **{**spec["optim"], "groups": [ParamGroupSection(**g) for g in spec["optim"]["groups"]]}
    )
    return tuple(tuple(g["names"]) for g in group_parameter_names(names, trainable, optim, fresh))


def largest_window(
    recipe: Recipe,
    memory_bytes: int,
    *,
    preset: str | None = None,
    device: str | None = None,
    config: VGGTConfig | None = None,
    image_hw: tuple[int, int] | None = None,
) -> int:
    """The longest training window (>= 2 frames) whose planned peak is at most ``memory_bytes``; 0 if
    not even 2 fit. The peak grows with the window, so a doubling then bisection finds it."""

    def fits(window: int) -> bool:
        plan = plan_recipe(
            recipe, preset=preset, device=device, config=config, window=window, image_hw=image_hw
        )
        return plan.peak <= memory_bytes

    if not fits(2):
        return 0
    low, high = 2, 4
    while high <= _WINDOW_CAP and fits(high):
        low, high = high, high * 2
    if high > _WINDOW_CAP:
        return low
    while high - low > 1:
        mid = (low + high) // 2
        low, high = (mid, high) if fits(mid) else (low, mid)
    return low


def _sizes(recipe: Recipe, plan_hw: tuple[int, int]) -> list[tuple[int, int]]:
    """The recipe's size first, then the usual heights at its width (multiples of the patch size)."""
    height, width = plan_hw
    others = [(h, width) for h in _HEIGHTS if h != height and h <= max(width, height)]
    return [(height, width), *others]


def budget_report(
    recipe: Recipe,
    memory_bytes: int,
    *,
    preset: str | None = None,
    device: str | None = None,
    config: VGGTConfig | None = None,
) -> str:
    """What ``gpa-adapt plan --recipe R --memory SIZE`` prints (see the module docstring)."""
    from gpa_adapt.adapt.params import match_parameters
    from gpa_adapt.losses import GPALoss
    from gpa_adapt.plan_inference import format_bytes
    from gpa_adapt.recipe import load_recipe

    kwargs = {"preset": preset, "device": device, "config": config}
    base = plan_recipe(recipe, **kwargs)
    size = (int(recipe.data.resize[0]), int(recipe.data.resize[1])) if _fixed(recipe) else None
    if size is None:
        raise ConfigError("plan --memory needs a recipe with data.resize [H, W] (e.g. data.resize=[154,518])")
    fixed = base.parameters + base.gradients + base.optimizer_state + base.optimizer_step
    lines = [
        f"memory budget {format_bytes(memory_bytes)}: the longest data.window that fits one training step",
        base.format().splitlines()[0],
        *[line for line in base.format().splitlines()[1:] if line.startswith("  ")],
        f"without activations: parameters, gradients, optimizer state and step {fixed / 2**30:.2f} GiB",
        "(tensor bytes; on a GPU leave about 1 GiB for the CUDA context and the allocator's slack)",
        f"{'size':<12}{'window':>8}{'peak GiB':>10}",
    ]
    for hw in _sizes(recipe, size):
        window = largest_window(recipe, memory_bytes, image_hw=hw, **kwargs)
        peak = plan_recipe(recipe, window=window, image_hw=hw, **kwargs).peak if window else None
        shown = f"{peak / 2**30:>10.2f}" if peak else f"{'-':>10}"
        mark = "   (the recipe's size)" if hw == size else ""
        lines.append(f"{f'{hw[0]}x{hw[1]}':<12}{window or 'none':>8}{shown}{mark}")
    own = largest_window(recipe, memory_bytes, image_hw=size, **kwargs)
    if own < recipe.data.window:
        need = plan_recipe(recipe, **kwargs).peak
        lines.append(
            f"the recipe's data.window={recipe.data.window} at {size[0]}x{size[1]} needs "
            f"{need / 2**30:.2f} GiB: it does not fit"
        )
    anchors = GPALoss.from_config(dict(recipe.loss) if recipe.loss else None).sampling.get("num_anchors") or 1
    if 0 < own < int(anchors):
        lines.append(
            f"a window of {own} also needs loss.sampling.num_anchors={own} (the recipe has {anchors})"
        )
    lines.append(f"other settings at {size[0]}x{size[1]}:")
    names = list(parameter_table(recipe_network_config(recipe, preset, config)))
    for label, extra in _ALTERNATIVES:
        changed = load_recipe(recipe, extra, check_components=False)
        if changed.freeze == recipe.freeze and changed.optim == recipe.optim:
            continue  # the recipe already does this
        match_parameters(names, list(changed.freeze.train), "freeze.train")
        window = largest_window(changed, memory_bytes, image_hw=size, **kwargs)
        lines.append(f"  {label}: window {window or 'none'}")
    return "\n".join(lines)


def _fixed(recipe: Recipe) -> bool:
    size = recipe.data.resize
    return isinstance(size, list | tuple) and len(size) == 2
