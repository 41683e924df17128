"""The forms of a recipe's ``loss`` section, normalised to :class:`gpa_adapt.losses.GPALoss` arguments.

``loss`` may be None (the paper's objective, :func:`default_loss_config`), a list of ``{name, weight,
**options}`` (exactly these terms) or a mapping ``{terms, sampling, aggregation, min_depth,
pair_chunk, blur_sigmas}`` merged over the defaults; ``terms`` itself comes as a list or a mapping.
Everything here checks and reshapes configuration; nothing computes a loss.
"""

from __future__ import annotations

import copy
import difflib
from collections.abc import Mapping, Sequence
from typing import Any

from torch import nn

from gpa_adapt.errors import ConfigError
from gpa_adapt.losses.sampling import sample_pairs

__all__ = [
    "SAMPLING_KEYS",
    "TOP_LEVEL_KEYS",
    "context_settings",
    "default_loss_config",
    "loss_arguments",
    "merge_config",
    "plain_config",
    "term_specs",
    "validate_sampling",
]

TOP_LEVEL_KEYS = ("terms", "sampling", "aggregation", "min_depth", "pair_chunk", "blur_sigmas")
SAMPLING_KEYS = ("mode", "num_anchors", "lambda_rev", "max_sources", "anchors")


def default_loss_config() -> dict[str, Any]:
    """The paper's full objective in mapping form (what ``GPALoss()`` builds).

    Values the paper does not state are Monodepth2 / SC-Depth defaults or documented choices:
    ``geo`` 0.1 and the detached ``1 - geo`` (sc_depth_pl), ``smooth`` 1e-3 (Monodepth2), decay
    ``alpha`` 0.1, ``conf`` 0.05, ``lambda_rev`` 1 (every target pixel counts the same, which is the
    paper's single average over V), 3 anchors (the S=10 setting), and weak pose auxiliaries
    (``cycle`` 0.1, ``pose_smooth`` 0.01, ``intrinsics`` 0.01) since the paper only calls them weak.
    """
    return {
        "terms": {
            "photo": {
                "weight": 1.0,
                "ssim_weight": 0.85,
                "geometric_weighting": True,
                "detach_geometric_weight": True,
            },
            "geo": {"weight": 0.1},
            "decay": {"enabled": True, "alpha": 0.1},
            "automask": {"enabled": True, "noise": 1e-5},
            "conf": {"weight": 0.05, "activation": "identity"},
            "smooth": {"weight": 1e-3},
            "cycle": {"weight": 0.1, "translation_weight": 1.0},
            "pose_smooth": {"weight": 0.01, "translation_weight": 1.0},
            "intrinsics": {"weight": 0.01},
        },
        "sampling": {"mode": "bidirectional", "num_anchors": 3, "lambda_rev": 1.0, "max_sources": None},
        "aggregation": {"name": "min_select", "mode": "min", "tau": 0.02},
        "min_depth": 1e-3,
        "pair_chunk": None,
        "blur_sigmas": [],
    }


def plain_config(cfg: Any) -> Any:
    """Turn omegaconf containers into plain dicts / lists (other inputs pass through)."""
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf
    except ImportError:  # pragma: no cover - omegaconf is a dependency
        return cfg
    if isinstance(cfg, DictConfig | ListConfig):
        return OmegaConf.to_container(cfg, resolve=True)
    return cfg


def term_specs(terms: Any) -> list[dict[str, Any]]:
    """Normalise the list or mapping form of ``terms`` into a list of ``{name, ...}`` dicts."""
    terms = plain_config(terms)
    if isinstance(terms, Mapping):
        specs = []
        for name, options in terms.items():
            options = plain_config(options)
            if options is None:
                options = {}
            if not isinstance(options, Mapping):
                raise ConfigError(f"loss.terms.{name} must be a mapping of options, got {options!r}")
            specs.append({"name": str(name), **options})
        return specs
    if isinstance(terms, Sequence) and not isinstance(terms, str):
        specs = []
        for i, spec in enumerate(terms):
            spec = plain_config(spec)
            if not isinstance(spec, Mapping) or "name" not in spec:
                raise ConfigError(f"loss.terms[{i}] must be a mapping with a 'name' key, got {spec!r}")
            specs.append(dict(spec))
        return specs
    raise ConfigError(
        f"loss.terms must be a list of {{name, weight, ...}} or a mapping, got {type(terms).__name__}"
    )


def merge_config(base: dict[str, Any], update: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in update.items():
        value = plain_config(value)
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge_config(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def context_settings(terms: Mapping[str, nn.Module]) -> dict[str, Any]:
    """Settings of the shared :class:`LossContext` declared by the terms (their ``context`` mappings).

    A term that defines a shared quantity (the ``photo`` term defines the photometric error that the
    auto-mask also reads) says so through ``context``; two terms that disagree are an error.
    """
    settings: dict[str, Any] = {}
    owner: dict[str, str] = {}
    for name, term in terms.items():
        for key, value in dict(getattr(term, "context", None) or {}).items():
            if key in settings and settings[key] != value:
                raise ConfigError(
                    f"loss terms {owner[key]!r} and {name!r} set the shared {key!r} to {settings[key]!r}"
                    f" and {value!r}; give them the same value"
                )
            settings[key], owner[key] = value, name
    return settings


def validate_sampling(sampling: Mapping[str, Any]) -> None:
    """Fail at construction, not at the first batch, on bad sampling values."""
    unknown = sorted(set(sampling) - set(SAMPLING_KEYS))
    if unknown:
        raise _unknown_key(f"loss.sampling.{unknown[0]}", SAMPLING_KEYS)
    anchors = sampling.get("anchors") or []
    try:
        frames = max([2, int(sampling.get("num_anchors") or 1), *(int(a) + 1 for a in anchors)])
        sample_pairs(frames, **sampling)
    except (TypeError, ValueError) as err:  # ConfigError is a ValueError
        text = str(err)
        raise ConfigError(
            f"loss.{text}" if text.startswith("sampling.") else f"loss.sampling: {text}"
        ) from None


def _unknown_key(key: str, allowed: Sequence[str]) -> ConfigError:
    """``unknown recipe key loss.x.y; did you mean 'z'? allowed: ...``"""
    close = difflib.get_close_matches(key.rsplit(".", 1)[-1], list(allowed), n=1, cutoff=0.5)
    hint = f"did you mean {close[0]!r}? " if close else ""
    return ConfigError(f"unknown recipe key {key}; {hint}allowed: {', '.join(allowed)}")


def loss_arguments(cfg: Any = None) -> dict[str, Any]:
    """Keyword arguments of ``GPALoss`` for a ``loss`` section in any of its forms (see the module)."""
    cfg = plain_config(cfg)
    if cfg is None:
        return {}
    if isinstance(cfg, Sequence) and not isinstance(cfg, str):
        return {"terms": cfg}
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"loss config must be a mapping or a list of terms, got {type(cfg).__name__}")
    unknown = sorted(set(cfg) - set(TOP_LEVEL_KEYS))
    if unknown:
        raise _unknown_key(f"loss.{unknown[0]}", TOP_LEVEL_KEYS)
    defaults = default_loss_config()
    terms = plain_config(cfg.get("terms"))
    if terms is None:
        terms = defaults["terms"]
    elif isinstance(terms, Mapping):
        terms = merge_config(defaults["terms"], terms)
    merged = merge_config(defaults, {k: v for k, v in cfg.items() if k != "terms"})
    return {
        "terms": terms,
        "sampling": merged["sampling"],
        "aggregation": merged["aggregation"],
        "min_depth": merged["min_depth"],
        "pair_chunk": merged["pair_chunk"],
        "blur_sigmas": merged["blur_sigmas"],
    }
