"""Adaptation: the Lightning module, its parts, whole runs and the one evaluation path.

Data flow of training: ``data`` (windows) -> ``losses`` (pair sampling, GPA objective) ->
``backbone`` (the VGGT network) -> ``adapt.heads`` (GPA reading of the heads) -> ``adapt.module``
(``GPAModule``: forward, steps, hooks) with ``adapt.network`` (loading, re-initialisation),
``adapt.params`` (the one parameter matcher), ``adapt.optim`` (AdamW, schedule) and ``adapt.export``
(safetensors with the recipe); ``adapt.load`` reads a module back from a file. ``adapt.run`` is what
``gpa-adapt fit`` / ``validate`` do, callable from Python; ``adapt.evaluate`` scores networks and
baselines for all of them.

Names are imported lazily so that the parameter matcher (used by the memory plan) costs no Lightning
import.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY: dict[str, str] = {
    "BranchOutput": "gpa_adapt.adapt.heads",
    "DEMO_CHECKPOINT": "gpa_adapt.adapt.network",
    "GPAModule": "gpa_adapt.adapt.module",
    "METRIC_KEYS": "gpa_adapt.adapt.evaluate",
    "RECIPE_METADATA_KEY": "gpa_adapt.adapt.export",
    "evaluate_model": "gpa_adapt.adapt.evaluate",
    "export_network": "gpa_adapt.adapt.export",
    "fit": "gpa_adapt.adapt.run",
    "load_module": "gpa_adapt.adapt.load",
    "load_network": "gpa_adapt.adapt.network",
    "match_parameters": "gpa_adapt.adapt.params",
    "prepare_network": "gpa_adapt.adapt.network",
    "read_embedded_recipe": "gpa_adapt.adapt.export",
    "resolve_source": "gpa_adapt.adapt.network",
    "score_trajectories": "gpa_adapt.adapt.evaluate",
    "score_trajectory": "gpa_adapt.adapt.evaluate",
    "trainable_parameters": "gpa_adapt.adapt.params",
    "validate": "gpa_adapt.adapt.run",
    "warmup_cosine": "gpa_adapt.adapt.optim",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'gpa_adapt.adapt' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
