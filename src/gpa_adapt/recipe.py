"""Recipes: omegaconf YAML files with inheritance, dot-list overrides and a validated schema.

A recipe is a YAML mapping. ``defaults: [base, kitti]`` names parent recipes, looked up next to the
file first and then in the packaged ``gpa_adapt/recipes`` folder; parents are merged in order, then
the file itself, then command-line overrides (``trainer.max_steps=200``). Every section is a typed
dataclass, so keys and value types are checked when the recipe is loaded, before anything is written:
an unknown key is a :class:`~gpa_adapt.errors.ConfigError` that names it and the closest valid key, a
value of the wrong type (``trainer.max_steps=abc``) names the key and the type expected. The
``trainer`` section also takes any other ``lightning.Trainer`` argument (checked against its
signature), ``loss`` is checked by :class:`gpa_adapt.losses.GPALoss`.
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
from collections.abc import Iterable, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import yaml
from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from gpa_adapt.errors import ConfigError
from gpa_adapt.recipe_schema import (
    INIT_MODES,
    BackboneSection,
    DataSection,
    EvalSection,
    FreezeSection,
    HeadsSection,
    OptimSection,
    ParamGroupSection,
    Recipe,
    TrainerSection,
)

__all__ = [
    "INIT_MODES",
    "BackboneSection",
    "DataSection",
    "EvalSection",
    "FreezeSection",
    "HeadsSection",
    "OptimSection",
    "ParamGroupSection",
    "Recipe",
    "TrainerSection",
    "list_recipes",
    "load_recipe",
    "recipe_path",
    "recipe_to_yaml",
]


def _packaged_dir() -> Path:
    return Path(str(resources.files("gpa_adapt") / "recipes"))


def list_recipes() -> list[str]:
    """Names of the packaged recipes (``ablations/<name>`` for the ablation set)."""
    root = _packaged_dir()
    return sorted(p.relative_to(root).with_suffix("").as_posix() for p in root.rglob("*.yaml"))


def recipe_path(name_or_path: str | Path, near: Path | None = None) -> Path:
    """Resolve a recipe name (``boreas``, ``ablations/no_automask``) or a path to a YAML file."""
    text = str(name_or_path)
    candidate = Path(text).expanduser()
    if candidate.suffix in (".yaml", ".yml") and candidate.is_file():
        return candidate
    names = [text] if text.endswith((".yaml", ".yml")) else [f"{text}.yaml", f"{text}.yml"]
    folders = ([near] if near is not None else []) + [_packaged_dir()]
    for folder in folders:
        for name in names:
            path = folder / name
            if path.is_file():
                return path
    close = difflib.get_close_matches(text, list_recipes(), n=1)
    hint = f"; did you mean {close[0]!r}?" if close else f"; packaged recipes: {', '.join(list_recipes())}"
    raise ConfigError(f"recipe {text!r} not found as a file or in {[str(f) for f in folders]}{hint}")


def _read_yaml(path: Path) -> DictConfig:
    try:
        cfg = OmegaConf.load(path)
    except (OSError, OmegaConfBaseException, ValueError, yaml.YAMLError) as err:
        reason = " ".join(str(err).split())
        raise ConfigError(f"cannot read recipe {path}: {reason}") from None
    if not isinstance(cfg, DictConfig):
        raise ConfigError(f"recipe {path} must be a YAML mapping, got {type(cfg).__name__}")
    return cfg


def _compose(path: Path, chain: tuple[Path, ...] = ()) -> DictConfig:
    """The file merged over its ``defaults`` parents (depth first, in order)."""
    path = path.resolve()
    if path in chain:
        loop = " -> ".join(str(p) for p in (*chain, path))
        raise ConfigError(f"recipe inheritance loop: {loop}")
    cfg = _read_yaml(path)
    parents = cfg.pop("defaults", [])
    if isinstance(parents, str):
        parents = [parents]
    if not isinstance(parents, ListConfig | list):
        raise ConfigError(f"{path}: 'defaults' must be a list of recipe names, got {parents!r}")
    merged = OmegaConf.create({})
    for parent in parents:
        merged = OmegaConf.merge(merged, _compose(recipe_path(str(parent), near=path.parent), (*chain, path)))
    return OmegaConf.merge(merged, cfg)


def _suggest(key: str, valid: Iterable[str]) -> str:
    close = difflib.get_close_matches(key, list(valid), n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else f"; valid keys: {', '.join(sorted(valid))}"


def _check_keys(data: Any, schema: type, where: str) -> None:
    """Raise on keys of ``data`` that are not fields of the dataclass ``schema`` (recursively)."""
    if not isinstance(data, dict):
        if data is None:
            return
        raise ConfigError(f"recipe key {where or '<root>'} must be a mapping, got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(schema)}
    for key, value in data.items():
        path = f"{where}.{key}" if where else str(key)
        if key not in fields:
            raise ConfigError(f"unknown recipe key {path!r}{_suggest(str(key), fields)}")
        sub = _dataclass_of(fields[key].type)
        if sub is not None:
            _check_keys(value, sub, path)
        item = _list_item_dataclass(fields[key].type)
        if item is not None and isinstance(value, list):
            for i, entry in enumerate(value):
                _check_keys(entry, item, f"{path}[{i}]")


_SECTION_TYPES: dict[str, type] = {
    "BackboneSection": BackboneSection,
    "DataSection": DataSection,
    "TrainerSection": TrainerSection,
    "HeadsSection": HeadsSection,
    "FreezeSection": FreezeSection,
    "OptimSection": OptimSection,
    "EvalSection": EvalSection,
    "ParamGroupSection": ParamGroupSection,
}


def _dataclass_of(annotation: Any) -> type | None:
    return _SECTION_TYPES.get(str(annotation))


def _list_item_dataclass(annotation: Any) -> type | None:
    text = str(annotation)
    if text.startswith("list[") and text.endswith("]"):
        return _SECTION_TYPES.get(text[5:-1])
    return None


def _trainer_parameters() -> list[str]:
    """Keyword arguments of ``lightning.Trainer`` (imported only when a recipe needs the check)."""
    import lightning

    params = inspect.signature(lightning.Trainer.__init__).parameters
    return [n for n, p in params.items() if n != "self" and p.kind is inspect.Parameter.KEYWORD_ONLY]


def _normalise(plain: dict[str, Any]) -> None:
    """Spell-outs the schema cannot express: other ``Trainer`` arguments go under ``trainer.options``;
    a single sequence spec becomes a list."""
    trainer = plain.get("trainer")
    if isinstance(trainer, dict):
        fields = {f.name for f in dataclasses.fields(TrainerSection)}
        extra = [key for key in trainer if key not in fields]
        if extra:
            accepted = _trainer_parameters()
            for key in extra:
                if key not in accepted:
                    hint = _suggest(str(key), sorted(fields | set(accepted)))
                    raise ConfigError(
                        f"unknown recipe key 'trainer.{key}'{hint} (the trainer section takes"
                        " lightning.Trainer's arguments)"
                    )
                trainer.setdefault("options", {})[key] = trainer.pop(key)
    data = plain.get("data")
    if isinstance(data, dict):
        for split in ("train", "val", "predict"):
            if isinstance(data.get(split), str | dict):
                data[split] = [data[split]]


def _check_components(recipe: Recipe) -> None:
    """Checks that import the configured components: the loss terms and the baseline names."""
    if recipe.loss:
        from gpa_adapt.losses import GPALoss

        GPALoss.from_config(dict(recipe.loss))


def _check_values(recipe: Recipe) -> None:
    if recipe.backbone.init not in INIT_MODES:
        raise ConfigError(
            f"recipe key backbone.init={recipe.backbone.init!r} is not one of {sorted(INIT_MODES)}"
            f"{_suggest(recipe.backbone.init, INIT_MODES).replace('valid keys', 'valid values')}"
        )
    if recipe.heads.mode not in ("gpa", "vggt"):
        raise ConfigError(f"recipe key heads.mode={recipe.heads.mode!r}; expected 'gpa' or 'vggt'")
    if recipe.data.window < 2:
        raise ConfigError(f"recipe key data.window={recipe.data.window}: a window needs at least 2 frames")
    if recipe.trainer.checkpoint_every_n_steps < 0:
        raise ConfigError(
            f"recipe key trainer.checkpoint_every_n_steps={recipe.trainer.checkpoint_every_n_steps}:"
            " expected 0 (only last.ckpt) or a positive number of steps"
        )
    if recipe.threads is not None and recipe.threads < 1:
        raise ConfigError(f"recipe key threads={recipe.threads}: expected a positive number of CPU threads")
    if recipe.optim.fresh_warmup_steps < 0 or recipe.optim.fresh_lr_scale <= 0:
        raise ConfigError(
            f"recipe keys optim.fresh_warmup_steps={recipe.optim.fresh_warmup_steps} and "
            f"optim.fresh_lr_scale={recipe.optim.fresh_lr_scale}: expected steps >= 0 and a scale > 0"
        )
    from gpa_adapt.metrics.depth import DEPTH_CROPS, DEPTH_SCALINGS

    if recipe.eval.depth_scaling not in DEPTH_SCALINGS:
        raise ConfigError(
            f"recipe key eval.depth_scaling={recipe.eval.depth_scaling!r} is not one of"
            f" {list(DEPTH_SCALINGS)}"
        )
    if recipe.eval.depth_crop is not None and recipe.eval.depth_crop not in DEPTH_CROPS:
        raise ConfigError(
            f"recipe key eval.depth_crop={recipe.eval.depth_crop!r}: expected null or one of"
            f" {sorted(DEPTH_CROPS)}"
        )
    if not recipe.eval.depth_max > 1e-3:
        raise ConfigError(f"recipe key eval.depth_max={recipe.eval.depth_max}: expected metres above 0.001")
    if not 0 < recipe.heads.min_depth < recipe.heads.max_depth:
        raise ConfigError(
            f"recipe keys heads.min_depth={recipe.heads.min_depth} and "
            f"heads.max_depth={recipe.heads.max_depth} "
            "must satisfy 0 < min_depth < max_depth"
        )


def _to_recipe(cfg: DictConfig, origin: str) -> Recipe:
    try:
        plain = OmegaConf.to_container(cfg, resolve=True)
    except OmegaConfBaseException as err:
        raise ConfigError(f"{origin}: cannot resolve recipe: {err}") from None
    if isinstance(plain, dict):
        _normalise(plain)
    _check_keys(plain, Recipe, "")
    try:
        typed = OmegaConf.merge(OmegaConf.structured(Recipe), plain)
        recipe = OmegaConf.to_object(typed)
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None)
        first_line = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ConfigError(f"{origin}: bad value for recipe key {key!r}: {first_line}") from None
    assert isinstance(recipe, Recipe)
    return recipe


def parse_overrides(overrides: Sequence[str]) -> DictConfig:
    """``["trainer.max_steps=200", "data.window=10"]`` as a config; malformed items are errors."""
    for item in overrides:
        if "=" not in item or item.startswith("="):
            raise ConfigError(f"override {item!r} must look like key.path=value")
    try:
        return OmegaConf.from_dotlist(list(overrides))
    except OmegaConfBaseException as err:
        raise ConfigError(f"bad override in {list(overrides)}: {err}") from None


def load_recipe(
    source: str | Path | dict[str, Any] | Recipe | None = None,
    overrides: Sequence[str] | dict[str, Any] = (),
    *,
    check_components: bool = True,
) -> Recipe:
    """A validated :class:`Recipe` from a name, a path, a mapping or a recipe, plus overrides.

    ``None`` gives the packaged ``base`` recipe. Mappings may carry ``defaults`` like files do
    (parents resolved among the packaged recipes).
    """
    if isinstance(source, Recipe):
        cfg = OmegaConf.structured(source)
        origin = "<Recipe>"
    elif isinstance(source, dict):
        data = dict(source)
        parents = data.pop("defaults", [])
        cfg = OmegaConf.create({})
        for parent in [parents] if isinstance(parents, str) else parents:
            cfg = OmegaConf.merge(cfg, _compose(recipe_path(parent)))
        cfg = OmegaConf.merge(cfg, OmegaConf.create(data))
        origin = "<mapping>"
    else:
        path = recipe_path("base" if source is None else source)
        cfg = _compose(path)
        origin = str(path)
    extra = OmegaConf.create(dict(overrides)) if isinstance(overrides, dict) else parse_overrides(overrides)
    cfg = OmegaConf.merge(cfg, extra)
    recipe = _to_recipe(cfg if isinstance(cfg, DictConfig) else OmegaConf.create({}), origin)
    _check_values(recipe)
    if check_components:
        _check_components(recipe)
    return recipe


def recipe_to_dict(recipe: Recipe) -> dict[str, Any]:
    """Plain nested containers (JSON/YAML-serialisable)."""
    container = OmegaConf.to_container(OmegaConf.structured(recipe), resolve=True)
    assert isinstance(container, dict)
    return container


def recipe_to_yaml(recipe: Recipe) -> str:
    """The resolved recipe as YAML text (what ``RUN_DIR/config.yaml`` holds)."""
    return OmegaConf.to_yaml(OmegaConf.structured(recipe))
