"""Name -> loss-term registry with lazy discovery of third-party terms through entry points.

A term is registered under a unique name with a *kind* that tells :class:`~gpa_adapt.losses.GPALoss`
where its output goes (see :mod:`gpa_adapt.losses` for the full contract)::

    @register_loss_term("my_term", kind="pixel")
    def my_term(ctx, scale: float = 1.0):
        return scale * (ctx.warped - ctx.target_images).abs().mean(dim=2)

Third-party packages expose terms without being imported by the user: declare an entry point in
the group ``gpa_adapt.loss_terms`` (``name = "package.module:object"``). The entry point is loaded
on the first lookup of ``name``; the loaded object is registered under ``name`` unless importing
its module already registered it. Built-in names win over plugins with the same name.
"""

from __future__ import annotations

import difflib
import inspect
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from typing import Any, TypeVar

from torch import nn

from gpa_adapt.errors import ConfigError

__all__ = [
    "ENTRY_POINT_GROUP",
    "TERM_KINDS",
    "TermEntry",
    "build_loss_term",
    "clear_plugin_cache",
    "get_loss_term",
    "list_loss_terms",
    "register_loss_term",
]

ENTRY_POINT_GROUP = "gpa_adapt.loss_terms"
TERM_KINDS = ("pixel", "weight", "mask", "confidence", "scalar", "aggregation")

T = TypeVar("T")


@dataclass(frozen=True)
class TermEntry:
    """A registered term: its name, kind and the class or function that builds / is it."""

    name: str
    kind: str
    factory: Callable[..., Any]

    @property
    def is_class(self) -> bool:
        """Whether ``factory`` is a class instantiated with the term's options."""
        return inspect.isclass(self.factory)


_REGISTRY: dict[str, TermEntry] = {}
_PLUGINS: dict[str, metadata.EntryPoint] | None = None


def register_loss_term(
    name: str, obj: T | None = None, *, kind: str | None = None, override: bool = False
) -> Any:
    """Register a loss term class or function under ``name``; usable as a decorator.

    Args:
        name: unique term name used in configs.
        obj: the term (when not used as a decorator). A class is instantiated with the term's
            options and must be callable as ``term(ctx)``; a function is called as
            ``fn(ctx, **options)``.
        kind: one of :data:`TERM_KINDS`; default: ``obj.kind`` if present, else ``"scalar"``.
        override: replace an existing registration instead of raising.

    Returns:
        ``obj`` unchanged (or a decorator when ``obj`` is None).
    """

    def decorate(target: T) -> T:
        resolved = kind or getattr(target, "kind", None) or "scalar"
        if resolved not in TERM_KINDS:
            raise ConfigError(f"loss term {name!r}: kind must be one of {TERM_KINDS}, got {resolved!r}")
        if not callable(target):
            raise ConfigError(
                f"loss term {name!r}: expected a class or function, got {type(target).__name__}"
            )
        if name in _REGISTRY and not override and _REGISTRY[name].factory is not target:
            raise ConfigError(
                f"loss term {name!r} is already registered by {_describe(_REGISTRY[name].factory)}; "
                "pass override=True to replace it"
            )
        _REGISTRY[name] = TermEntry(name=name, kind=resolved, factory=target)
        return target

    return decorate if obj is None else decorate(obj)


def _describe(obj: Any) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}"


def _plugin_entry_points() -> dict[str, metadata.EntryPoint]:
    global _PLUGINS
    if _PLUGINS is None:
        _PLUGINS = {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}
    return _PLUGINS


def clear_plugin_cache() -> None:
    """Forget the discovered entry points so the next lookup scans ``sys.path`` again."""
    global _PLUGINS
    _PLUGINS = None


def get_loss_term(name: str) -> TermEntry:
    """The registered term ``name``, loading its entry-point plugin on first use."""
    if name in _REGISTRY:
        return _REGISTRY[name]
    entry_point = _plugin_entry_points().get(name)
    if entry_point is None:
        known = list_loss_terms()
        close = difflib.get_close_matches(str(name), known, n=1, cutoff=0.5)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise ConfigError(f"unknown loss term {name!r}; {hint}known terms: {', '.join(known)}")
    try:
        loaded = entry_point.load()
    except Exception as exc:
        raise ConfigError(
            f"loss-term plugin {name!r} (entry point {entry_point.value!r} in group "
            f"{ENTRY_POINT_GROUP!r}) failed to load: {type(exc).__name__}: {exc}"
        ) from exc
    if name not in _REGISTRY:
        register_loss_term(name, loaded)
    return _REGISTRY[name]


def list_loss_terms(kind: str | None = None) -> list[str]:
    """Sorted names of the built-in, registered and discoverable (not yet loaded) terms.

    With ``kind``, only loaded terms of that kind are listed.
    """
    if kind is not None:
        return sorted(name for name, entry in _REGISTRY.items() if entry.kind == kind)
    return sorted(set(_REGISTRY) | set(_plugin_entry_points()))


class FunctionTerm(nn.Module):
    """Wraps a plain function term ``fn(ctx, **options)`` so every term is an ``nn.Module``."""

    def __init__(self, fn: Callable[..., Any], kind: str, options: dict[str, Any]) -> None:
        super().__init__()
        self.fn = fn
        self.kind = kind
        self.options = dict(options)

    def forward(self, *args: Any) -> Any:
        return self.fn(*args, **self.options)

    def extra_repr(self) -> str:
        return f"{_describe(self.fn)}, options={self.options}"


def build_loss_term(name: str, options: dict[str, Any] | None = None) -> nn.Module:
    """Instantiate term ``name`` with ``options``; bad option names raise :class:`ConfigError` naming
    ``loss.terms.<name>.<option>`` and the nearest option the term takes."""
    entry = get_loss_term(name)
    options = dict(options or {})
    skip = 0 if entry.is_class else 1  # a function term's first argument is the loss context
    _check_option_names(name, entry.factory, options, skip)
    if entry.is_class:
        try:
            inspect.signature(entry.factory).bind_partial(**options)
        except TypeError as exc:
            raise ConfigError(f"loss.terms.{name}: invalid options {sorted(options)}: {exc}") from None
        term = entry.factory(**options)
        if not isinstance(term, nn.Module):
            term = FunctionTerm(term, entry.kind, {})
        term.kind = entry.kind
        return term
    try:
        inspect.signature(entry.factory).bind(None, **options)
    except TypeError as exc:
        raise ConfigError(f"loss.terms.{name}: invalid options {sorted(options)}: {exc}") from None
    return FunctionTerm(entry.factory, entry.kind, options)


def _check_option_names(name: str, factory: Any, options: dict[str, Any], skip: int) -> None:
    """Refuse the first option the term does not take, suggesting the nearest one it does."""
    if isinstance(factory, type) and factory.__init__ is nn.Module.__init__:
        accepted: list[str] = []  # a module without its own __init__ takes no options
    else:
        params = list(inspect.signature(factory).parameters.values())[skip:]
        if any(p.kind is p.VAR_KEYWORD for p in params):
            return
        accepted = [p.name for p in params if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)]
    unknown = [key for key in options if key not in accepted]
    if not unknown:
        return
    close = difflib.get_close_matches(unknown[0], accepted, n=1, cutoff=0.5)
    hint = f"did you mean {close[0]!r}? " if close else ""
    raise ConfigError(
        f"unknown recipe key loss.terms.{name}.{unknown[0]}; {hint}term {name!r} takes "
        f"{', '.join(accepted) or 'no options besides weight and enabled'}"
    )
