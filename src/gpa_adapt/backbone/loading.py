"""Load a VGGT-compatible backbone from a checkpoint file, folder, hub cache or module.

``load_backbone(source)`` accepts

* a ``.safetensors`` file (parsed by :mod:`gpa_adapt.backbone.checkpoint_files` and read tensor by
  tensor with plain ``readinto`` calls: no memory map stays attached to the model, and the page
  cache is not counted in the process's resident memory);
* a ``.pt`` / ``.pth`` / ``.bin`` file, read only with ``torch.load(weights_only=True)``: a pickle
  that needs code to unpickle is refused, never executed;
* a folder holding ``model.safetensors`` (preferred) or ``model.pt``;
* a Hugging Face hub-cache folder ``models--ORG--NAME`` (``refs/<revision>`` names the snapshot),
  or the hub folder above it together with ``repo_id="ORG/NAME"`` (no ``huggingface_hub`` needed);
* an ``nn.Module`` with an ``aggregator`` and ``*_head`` children (wrapped, never copied).

Keys may carry a prefix such as ``module.`` or ``model.`` (found automatically: whatever precedes
``aggregator.camera_token``); tensors outside the prefix are ignored and listed in the report.

The network is built with its parameters on the meta device (buffers stay real: they are not in
the checkpoint) and each parameter is replaced by the tensor read from the file
(``load_state_dict(assign=True)``), converted to ``dtype`` and moved to ``device`` one at a time, so
peak host memory stays close to one copy of the weights.

Config: the ``config`` argument, else JSON stored in the safetensors metadata under
``"gpa_adapt.config"`` (``VGGTConfig.to_dict()``, written by :func:`save_backbone`), else inferred
from the tensor shapes by :func:`~gpa_adapt.backbone.config_inference.infer_config`.

Around it: the file formats in :mod:`~gpa_adapt.backbone.checkpoint_files`, the key layout, the
metadata config and :func:`save_backbone` in :mod:`~gpa_adapt.backbone.checkpoint_layout`, module
sources in :mod:`~gpa_adapt.backbone.module_source` and the :class:`LoadReport` in
:mod:`~gpa_adapt.backbone.load_report`; this module re-exports their public names.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from gpa_adapt.backbone.checkpoint_files import (
    TensorFile,
    first_keys,
    open_tensor_file,
    read_checkpoint_shapes,
    resolve_checkpoint,
    write_safetensors,
)
from gpa_adapt.backbone.checkpoint_layout import (
    CONFIG_METADATA_KEY,
    config_from_metadata,
    detect_prefix,
    head_of_key,
    read_checkpoint_config,
    save_backbone,
)
from gpa_adapt.backbone.config import VGGTConfig
from gpa_adapt.backbone.config_inference import apply_overrides, infer_config, infer_config_with_assumptions
from gpa_adapt.backbone.load_report import LoadReport
from gpa_adapt.backbone.module_source import without_heads, wrap_module
from gpa_adapt.errors import CheckpointError, ConfigError

if TYPE_CHECKING:
    from gpa_adapt.backbone.vggt import VGGT

__all__ = [
    "CONFIG_METADATA_KEY",
    "LoadReport",
    "apply_overrides",
    "empty_vggt",
    "infer_config",
    "infer_config_with_assumptions",
    "load_backbone",
    "read_checkpoint_config",
    "read_checkpoint_shapes",
    "resolve_checkpoint",
    "save_backbone",
    "without_heads",
    "write_safetensors",
]

logger = logging.getLogger(__name__)

HEADS: tuple[str, ...] = VGGTConfig.HEADS


# --------------------------------------------------------------------------------------------
# Building on the meta device


@contextlib.contextmanager
def _parameters_on_meta() -> Iterator[None]:
    """Every parameter registered inside the block lives on the meta device; buffers stay real.

    Buffers (image normalisation, tracker window offsets) are not in checkpoints, so they must be
    computed for real; parameters are replaced by the checkpoint tensors afterwards. Not thread-safe
    (patches ``nn.Module.register_parameter`` for the duration of the build).
    """
    original = nn.Module.register_parameter

    def register_on_meta(module: nn.Module, name: str, param: nn.Parameter | None) -> None:
        if param is not None and param.device.type != "meta":
            param = nn.Parameter(param.to("meta"), requires_grad=param.requires_grad)
        original(module, name, param)

    nn.Module.register_parameter = register_on_meta  # type: ignore[method-assign]
    try:
        yield
    finally:
        nn.Module.register_parameter = original  # type: ignore[method-assign]


def empty_vggt(config: VGGTConfig) -> VGGT:
    """A :class:`VGGT` whose parameters are on the meta device (buffers real): allocates no weights.

    For a network whose weights come next from a file, ``load_state_dict(state, assign=True)``; a
    parameter left unfilled stays on meta (and fails on first use).
    """
    from gpa_adapt.backbone.vggt import build_vggt

    with _parameters_on_meta():
        return build_vggt(config)


def _build(config: VGGTConfig, *, on_meta: bool, where: str) -> nn.Module:
    from gpa_adapt.backbone.vggt import build_vggt

    try:
        if on_meta:
            with _parameters_on_meta():
                return build_vggt(config)
        return build_vggt(config)
    except (ConfigError, ValueError, TypeError) as err:
        raise CheckpointError(f"cannot build the network for {where}: {err}") from None


def _mismatch_message(where: str, heads: Sequence[str], missing, unexpected, mismatched) -> str:
    lines = [f"{where} does not fit the network (heads: {', '.join(heads) or 'none'}):"]
    if missing:
        lines.append(
            f"  {len(missing)} missing keys (in the network, not in the file): {first_keys(missing)}"
        )
    if unexpected:
        lines.append(
            f"  {len(unexpected)} unexpected keys (in the file, not in the network): {first_keys(unexpected)}"
        )
    if mismatched:
        shown = first_keys(
            [f"{k}: expected {tuple(want)}, found {tuple(got)}" for k, want, got in mismatched], "; "
        )
        lines.append(f"  {len(mismatched)} shape mismatches (key: expected, found): {shown}")
    return "\n".join(lines)


def _as_dtype(dtype: torch.dtype | str | None) -> torch.dtype | None:
    """``None`` or a floating torch dtype, also given by name (``"bfloat16"``)."""
    if dtype is None:
        return None
    value = dtype if isinstance(dtype, torch.dtype) else getattr(torch, str(dtype), None)
    if not isinstance(value, torch.dtype) or not value.is_floating_point:
        raise ConfigError(f"dtype {dtype!r} is not a floating torch dtype such as 'float32' or 'bfloat16'")
    return value


def _as_device(device: str | torch.device) -> torch.device:
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ConfigError(f"device {device!r} is not a torch device: {err}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {device} requested but CUDA is not available")
    return device


# --------------------------------------------------------------------------------------------
# Public entry points


def load_backbone(
    source: str | os.PathLike[str] | nn.Module,
    config: VGGTConfig | None = None,
    *,
    device: str | torch.device = "cpu",
    dtype: torch.dtype | str | None = None,
    heads: Sequence[str] = HEADS,
    strict: bool = True,
    return_report: bool = False,
    overrides: Mapping[str, Any] | None = None,
    prefix: str | None = None,
    repo_id: str | None = None,
    revision: str = "main",
) -> VGGT | tuple[VGGT, LoadReport]:
    """A :class:`~gpa_adapt.backbone.vggt.VGGT` with the weights of ``source``.

    Args:
        source: checkpoint file, folder, hub-cache folder, or a VGGT-like ``nn.Module``.
        config: network config; default: safetensors metadata, else inferred from shapes.
        device, dtype: where and in which floating dtype the parameters end up (``dtype=None``
            keeps the stored dtype). Ignored for module sources, which are never moved.
        heads: heads to build; checkpoint keys of the others are skipped on purpose (reported in
            ``report.skipped``, never an error). Requested heads that the config lacks are left out
            with a warning (``report.absent_heads``).
        strict: missing or unexpected keys are errors; with ``False`` they are reported, missing
            parameters keep their random initialisation. Shape mismatches are always errors.
        return_report: return ``(model, LoadReport)``; the report is also ``model.load_report``
            for file sources.
        overrides: dotted config fields replacing inferred/metadata values (``{"camera_head.num_heads": 4}``).
        prefix: key prefix to strip; default: detected.
        repo_id, revision: pick ``models--ORG--NAME`` in a hub folder, and its ref or snapshot.

    Module sources are validated (an ``aggregator``, the requested heads, no meta tensors) and
    returned as is when they hold exactly the requested heads. When they hold more, a shallow view
    is returned: a new top-level object sharing every submodule and parameter with the caller's
    module, with the extra heads set to ``None``; the caller's module is never modified.

    Raises:
        CheckpointError: the file is missing, not a checkpoint, truncated/corrupt, needs code to
            unpickle, or its keys/shapes do not fit the network.
    """
    heads = (heads,) if isinstance(heads, str) else tuple(heads)
    unknown = set(heads) - set(HEADS)
    if unknown:
        raise ConfigError(f"unknown head(s) {sorted(unknown)}; expected a subset of {list(HEADS)}")
    if isinstance(source, nn.Module):
        model, report = wrap_module(source, heads, device, _as_dtype(dtype))
        return (model, report) if return_report else model
    path = resolve_checkpoint(source, repo_id=repo_id, revision=revision)
    reader = open_tensor_file(path)
    try:
        model, report = _load_file(
            reader, config, _as_device(device), _as_dtype(dtype), heads, strict, overrides, prefix
        )
    finally:
        reader.close()
    model.load_report = report
    logger.info(report.summary())
    return (model, report) if return_report else model


def _load_file(
    reader: TensorFile,
    config: VGGTConfig | None,
    device: torch.device,
    dtype: torch.dtype | None,
    heads: tuple[str, ...],
    strict: bool,
    overrides: Mapping[str, Any] | None,
    prefix: str | None,
) -> tuple[nn.Module, LoadReport]:
    where = f"checkpoint {reader.path}"
    shapes = reader.shapes()
    if prefix is None:
        prefix = detect_prefix(list(shapes), where)
    names = {key[len(prefix) :]: key for key in shapes if key.startswith(prefix)}
    ignored = sorted(key for key in shapes if not key.startswith(prefix))
    model_shapes = {name: shapes[key] for name, key in names.items()}

    assumed: dict[str, Any] = {}
    if config is not None:
        config_source = "argument"
    elif (config := config_from_metadata(reader.metadata, where)) is not None:
        config_source = "metadata"
    else:
        config, assumed = infer_config_with_assumptions(model_shapes, where=where)
        config_source = "inferred"
        logger.info("config inferred from the shapes of %s; by convention: %s", reader.path, assumed)
    if overrides:
        config = apply_overrides(config, overrides)
        for key in overrides:
            assumed.pop(key, None)

    kept = tuple(h for h in heads if h in config.heads)
    absent = tuple(h for h in heads if h not in config.heads)
    if absent:
        logger.warning("%s: requested head(s) %s are not in the config; building without them", where, absent)
    config = config.with_heads(kept)
    skipped = sorted(name for name in model_shapes if head_of_key(name) not in (None, *kept))
    if skipped:
        logger.info("%s: skipping %d tensors of switched-off heads", where, len(skipped))
    wanted = {name: shape for name, shape in model_shapes.items() if head_of_key(name) in (None, *kept)}

    probe = _build(config, on_meta=True, where=where)
    expected = {name: tuple(t.shape) for name, t in probe.state_dict().items()}
    missing = sorted(set(expected) - set(wanted))
    unexpected = sorted(set(wanted) - set(expected))
    mismatched = [
        (k, expected[k], wanted[k]) for k in sorted(set(expected) & set(wanted)) if expected[k] != wanted[k]
    ]
    if mismatched or (strict and (missing or unexpected)):
        raise CheckpointError(_mismatch_message(where, kept, missing, unexpected, mismatched))
    if missing or unexpected:
        logger.warning(_mismatch_message(where, kept, missing, unexpected, []))

    model = probe if not missing else _build(config, on_meta=False, where=where)
    state: dict[str, Tensor] = {}
    for name in expected:
        if name not in wanted:
            continue
        tensor = reader.read(names[name])
        reader.release(names[name])
        target_dtype = dtype if dtype is not None and tensor.is_floating_point() else tensor.dtype
        state[name] = tensor.to(device=device, dtype=target_dtype, copy=False)
    model.load_state_dict(state, strict=False, assign=True)
    del state
    _finish_buffers(model, device, dtype)
    report = LoadReport(
        source=str(reader.path),
        config_source=config_source,
        heads=kept,
        prefix=prefix,
        loaded=len(expected) - len(missing),
        skipped=tuple(skipped),
        missing=tuple(missing),
        unexpected=tuple(unexpected),
        ignored=tuple(ignored),
        absent_heads=absent,
        assumed=assumed,
    )
    return model, report


def _finish_buffers(model: nn.Module, device: torch.device, dtype: torch.dtype | None) -> None:
    """Fail loudly if anything stayed on meta, then move buffers (and fresh parameters) to ``device``."""
    left = [n for n, t in (*model.named_parameters(), *model.named_buffers()) if t.device.type == "meta"]
    if left:
        raise CheckpointError(f"internal error: tensors not filled from the checkpoint: {first_keys(left)}")
    model.to(device=device, dtype=dtype)
