"""Recipes: omegaconf YAML files with inheritance, dot-list overrides and a validated schema.

A recipe is a YAML mapping. ``defaults: [base, kitti]`` names parent recipes, looked up next to the
file first and then in the packaged ``gpa_adapt/recipes`` folder; parents are merged in order, then
the file itself, then command-line overrides (``trainer.max_steps=200``). Every section is a typed
dataclass, so keys and value types are checked when the recipe is loaded, before anything is written:
an unknown key is a :class:`~gpa_adapt.errors.ConfigError` that names it and the closest valid key, a
value of the wrong type (``trainer.max_steps=abc``) names the key and the type expected, and the
whole resolved recipe is then checked once by :func:`gpa_adapt.recipe_checks.check_recipe` (ranges,
names, contradicting settings; ``loss`` through :class:`gpa_adapt.losses.GPALoss`). The ``trainer``
section also takes any other ``lightning.Trainer`` argument (checked against its signature).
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
from gpa_adapt.recipe_checks import check_recipe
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
    if recipe.heads.depth_reading == "auto":
        recipe.heads.depth_reading = "vggt" if recipe.backbone.init == "full" else "monodepth2"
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
    except yaml.YAMLError as err:
        item = next((o for o in overrides if not _parses(o)), list(overrides))
        where = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ConfigError(
            f"override {item!r}: its value is not valid YAML ({where}); write flow mappings with a"
            " space after each colon, e.g. optim.groups=[{params: [aggregator.*], lr_scale: 0.1}]"
        ) from None


def _parses(item: str) -> bool:
    try:
        OmegaConf.from_dotlist([item])
    except (OmegaConfBaseException, yaml.YAMLError):
        return False
    return True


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
    check_recipe(recipe, components=check_components)
    return recipe


def recipe_to_dict(recipe: Recipe) -> dict[str, Any]:
    """Plain nested containers (JSON/YAML-serialisable)."""
    container = OmegaConf.to_container(OmegaConf.structured(recipe), resolve=True)
    assert isinstance(container, dict)
    return container


def recipe_to_yaml(recipe: Recipe) -> str:
    """The resolved recipe as YAML text (what ``RUN_DIR/config.yaml`` holds)."""
    return OmegaConf.to_yaml(OmegaConf.structured(recipe))
