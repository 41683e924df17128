"""``GPAModule``: the Lightning module that adapts a VGGT-compatible network self-supervised.

It owns the network (``self.model``: aggregator, camera head, depth head), the GPA reading of the
heads (:mod:`gpa_adapt.heads`), the trainable set chosen by the recipe, the optimizer and schedule,
and the loss (:class:`gpa_adapt.losses.GPALoss`). ``predict_window`` serves
:func:`gpa_adapt.inference.predict_trajectory`; ``export`` writes a safetensors checkpoint that
:func:`gpa_adapt.backbone.load_backbone` reads back.
"""

from __future__ import annotations

import contextlib
import fnmatch
import json
import math
import os
import tempfile
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch import Tensor, nn

from gpa_adapt.backbone import VGGT, VGGTConfig, build_vggt
from gpa_adapt.errors import CheckpointError, ConfigError, DataError
from gpa_adapt.heads import BranchOutput, gpa_camera, gpa_depth, init_fresh_camera_head, vggt_camera
from gpa_adapt.recipe import INIT_MODES, Recipe, load_recipe, recipe_to_dict

__all__ = ["DEMO_CHECKPOINT", "GPAModule", "resolve_source", "select_parameters"]

#: The packaged tiny checkpoint (``backbone.source: demo``), pre-trained supervised on ``clear`` streets.
DEMO_CHECKPOINT = Path(__file__).parent / "assets" / "demo-clear.safetensors"

_GPA_HEADS = ("camera", "depth")

# Frozen modules are in eval mode on purpose (see GPAModule.train); Lightning warns about it at fit start.
warnings.filterwarnings("ignore", message=r"Found \d+ module\(s\) in eval mode at the start of training")
CONFIG_METADATA_KEY = "gpa_adapt.config"
RECIPE_METADATA_KEY = "gpa_adapt.recipe"


def resolve_source(source: str | os.PathLike[str] | nn.Module) -> str | Path | nn.Module:
    """``"demo"`` -> the packaged checkpoint; other strings/paths and modules pass through."""
    if isinstance(source, str) and source == "demo":
        if not DEMO_CHECKPOINT.is_file():
            raise CheckpointError(
                f"the packaged demo checkpoint {DEMO_CHECKPOINT} is missing; "
                "rebuild it with `python scripts/make_demo_checkpoint.py`"
            )
        return DEMO_CHECKPOINT
    return source


def _load_network(source: str | os.PathLike[str] | nn.Module, strict: bool = True, seed: int = 0) -> VGGT:
    """A camera+depth network from a checkpoint, a module or ``preset:<name>`` (random, seeded)."""
    if isinstance(source, str) and source.startswith("preset:"):
        config = VGGTConfig.preset(source.split(":", 1)[1]).with_heads(_GPA_HEADS)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return build_vggt(config)
    from gpa_adapt.backbone import load_backbone

    return load_backbone(resolve_source(source), heads=_GPA_HEADS, strict=strict)


def _matches(name: str, pattern: str) -> bool:
    """A glob matches a parameter name or any module prefix of it."""
    if fnmatch.fnmatchcase(name, pattern) or fnmatch.fnmatchcase(name, pattern + ".*"):
        return True
    parts = name.split(".")
    return any(fnmatch.fnmatchcase(".".join(parts[:i]), pattern) for i in range(1, len(parts)))


def select_parameters(names: Iterable[str], patterns: Iterable[str], where: str) -> set[str]:
    """Names matched by any of ``patterns``; a pattern that matches nothing is a ConfigError."""
    names = list(names)
    chosen: set[str] = set()
    for pattern in patterns:
        hits = {n for n in names if _matches(n, pattern)}
        if not hits:
            import difflib

            modules = sorted({".".join(n.split(".")[:k]) for n in names for k in (1, 2)})
            close = difflib.get_close_matches(pattern, modules, n=1, cutoff=0.4)
            hint = (
                f"; did you mean {close[0]!r}?"
                if close
                else f"; top-level modules: {sorted({n.split('.')[0] for n in names})}"
            )
            raise ConfigError(f"recipe key {where}: pattern {pattern!r} matches no parameter{hint}")
        chosen |= hits
    return chosen


def _reinitialise(model: VGGT, patterns: Iterable[str], seed: int) -> list[str]:
    """Draw the parameters matched by ``patterns`` afresh (the constructor's init), returns their names."""
    patterns = list(patterns)
    if not patterns:
        return []
    targets = select_parameters([n for n, _ in model.named_parameters()], patterns, "backbone.reinit")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        fresh = build_vggt(model.config)
    fresh_params = dict(fresh.named_parameters())
    with torch.no_grad():
        for name, param in model.named_parameters():
            if name in targets:
                param.copy_(fresh_params[name])
    return sorted(targets)


def _frozen_modules(model: nn.Module) -> list[nn.Module]:
    """The largest submodules whose parameters are all frozen (they run in eval mode)."""
    found: list[nn.Module] = []

    def visit(module: nn.Module) -> None:
        params = list(module.parameters())
        if params and not any(p.requires_grad for p in params):
            found.append(module)
            return
        for child in module.children():
            visit(child)

    visit(model)
    return found


class GPAModule(L.LightningModule):
    """Self-supervised GPA adaptation of a VGGT-compatible network.

    Build it with :meth:`from_backbone` (checkpoint or module plus a recipe); the plain constructor
    is what :meth:`load_from_checkpoint` uses and takes the network as it is (no re-initialisation).

    Args:
        recipe: a recipe name, path, mapping or :class:`~gpa_adapt.recipe.Recipe` (default ``base``).
        vggt_config: the network's :class:`VGGTConfig` as a dict; only needed without ``model``.
        model: the network; a random one is built from ``vggt_config`` when omitted.
    """

    def __init__(
        self,
        recipe: str | dict[str, Any] | Recipe | None = None,
        vggt_config: dict[str, Any] | None = None,
        model: VGGT | None = None,
    ) -> None:
        super().__init__()
        self.recipe: Recipe = (
            recipe if isinstance(recipe, Recipe) else load_recipe(recipe, check_components=False)
        )
        if model is None:
            if vggt_config is None:
                raise ConfigError("GPAModule needs a model or a vggt_config")
            model = build_vggt(VGGTConfig.from_dict(vggt_config))
        for head in ("point_head", "track_head"):
            if getattr(model, head, None) is not None:
                setattr(model, head, None)
                model.config = model.config.with_heads([h for h in model.config.heads if h != head[:-5]])
        if model.camera_head is None or model.depth_head is None:
            raise CheckpointError("the network needs a camera head and a depth head for GPA adaptation")
        self.model = model
        self.save_hyperparameters(
            {"recipe": recipe_to_dict(self.recipe), "vggt_config": model.config.to_dict()}, logger=False
        )
        from gpa_adapt.losses import GPALoss

        self.loss_fn = GPALoss.from_config(dict(self.recipe.loss)) if self.recipe.loss else GPALoss()
        self.skipped_steps = 0
        self.trainable_names: list[str] = []
        self._frozen: list[nn.Module] = []
        self.apply_freeze()
        self.model.aggregator.gradient_checkpointing = bool(self.recipe.optim.activation_checkpointing)

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_backbone(
        cls,
        source: str | os.PathLike[str] | nn.Module,
        recipe: str | os.PathLike[str] | dict[str, Any] | Recipe | None = None,
        **overrides: Any,
    ) -> GPAModule:
        """A module ready for ``Trainer.fit``: weights from ``source``, fresh parts per recipe.

        ``source`` is anything :func:`gpa_adapt.backbone.load_backbone` takes (path or module),
        ``"demo"`` or ``"preset:<name>"``. ``overrides`` are recipe keys in dot form with ``__``
        for dots (``optim__lr=1e-5``) or plain dotted strings via ``**{"optim.lr": 1e-5}``.
        """
        dotted = {key.replace("__", "."): value for key, value in overrides.items()}
        recipe_obj = load_recipe(
            recipe if not isinstance(recipe, os.PathLike) else str(recipe),
            _nest(dotted),
            check_components=False,
        )
        network = _load_network(source, recipe_obj.backbone.strict, recipe_obj.seed)
        patterns = (
            recipe_obj.backbone.reinit
            if recipe_obj.backbone.reinit is not None
            else list(INIT_MODES[recipe_obj.backbone.init])
        )
        fresh = _reinitialise(network, patterns, recipe_obj.seed)
        if any(n.startswith("camera_head.") for n in fresh) and recipe_obj.heads.mode == "gpa":
            init_fresh_camera_head(
                network.camera_head, recipe_obj.heads.init_fov_deg, _data_aspect(recipe_obj)
            )
        module = cls(recipe_obj, model=network)
        module.reinitialised = fresh
        return module

    def apply_freeze(self) -> None:
        """Set ``requires_grad`` from the recipe's ``freeze`` globs; frozen modules go to eval mode."""
        names = [n for n, _ in self.model.named_parameters()]
        trainable = select_parameters(names, self.recipe.freeze.train, "freeze.train")
        trainable -= select_parameters(names, self.recipe.freeze.freeze, "freeze.freeze")
        for name, param in self.model.named_parameters():
            param.requires_grad_(name in trainable)
        self.trainable_names = sorted(trainable)
        self._frozen = _frozen_modules(self.model)
        for module in self._frozen:
            module.eval()

    def train(self, mode: bool = True) -> GPAModule:
        """Like ``nn.Module.train`` but frozen modules stay in eval mode (no dropout, fixed statistics)."""
        super().train(mode)
        for module in self._frozen:
            module.eval()
        return self

    # ------------------------------------------------------------------ forward

    def _aggregate(self, images: Tensor) -> tuple[list[Tensor], int]:
        frozen_backbone = not any(p.requires_grad for p in self.model.aggregator.parameters())
        context = torch.no_grad() if frozen_backbone else contextlib.nullcontext()
        with context:
            return self.model.aggregator(images)

    def forward(self, images: Tensor, intrinsics: Tensor | None = None) -> BranchOutput:
        """Predictions for windows ``images (B, S, 3, H, W)`` with data-set K ``(B, 3, 3)``.

        In ``heads.mode: gpa`` the heads are read as GPA branches (module docstring of
        :mod:`gpa_adapt.heads`); in ``vggt`` mode as VGGT reads them (normalised scale, depth
        straight from the head).
        """
        if images.dim() != 5 or images.shape[2] != 3:
            raise DataError(f"images must be (B, S, 3, H, W), got shape {tuple(images.shape)}")
        tokens, patch_start = self._aggregate(images)
        height, width = images.shape[-2:]
        with torch.autocast(device_type=images.device.type, enabled=False):
            tokens = [t.float() for t in tokens]
            encoding = self.model.camera_head(tokens)[-1]
            depth_raw, conf = self.model.depth_head(tokens, images.float(), patch_start)
        if self.recipe.heads.mode == "vggt":
            poses, K = vggt_camera(encoding, (height, width))
            depth = depth_raw[..., 0].float()
            return BranchOutput(poses, K, depth, 1.0 / depth.clamp_min(1e-6), conf.float())
        if intrinsics is None:
            intrinsics = vggt_camera(encoding.detach(), (height, width))[1]
        poses, K = gpa_camera(
            encoding,
            (height, width),
            intrinsics,
            self.recipe.heads.focal_range,
            self.recipe.heads.principal_range,
        )
        depth, disp = gpa_depth(depth_raw, self.recipe.heads.min_depth, self.recipe.heads.max_depth)
        return BranchOutput(poses, K, depth, disp, conf.float())

    @torch.no_grad()
    def predict_window(self, images: Tensor, intrinsics: Tensor | None = None) -> Any:
        """One window ``(S, 3, H, W)`` (K ``(3, 3)`` of those pixels) -> ``WindowPrediction``.

        In GPA mode without ``intrinsics`` the prediction carries no K, so that
        :func:`~gpa_adapt.inference.predict_trajectory` uses the window's own (data set) K.
        """
        from gpa_adapt.inference import WindowPrediction

        was_training = self.training
        self.eval()
        try:
            param = next(self.model.parameters())
            batch_K = None if intrinsics is None else intrinsics[None].to(param.device, torch.float32)
            out = self(images[None].to(param.device, torch.float32), batch_K)
        finally:
            self.train(was_training)
        # GPA geometry is tied to the data set's K: without one, let the caller use the window's K.
        known_K = intrinsics is not None or self.recipe.heads.mode == "vggt"
        return WindowPrediction(
            poses=out.poses[0].double().cpu(),
            depth=out.depth[0].cpu(),
            conf=out.conf[0].cpu(),
            intrinsics=out.intrinsics[0].double().cpu() if known_K else None,
        )

    # ------------------------------------------------------------------ training

    def _loss(self, batch: dict[str, Any]) -> Any:
        images = batch["images"]
        intrinsics = batch["intrinsics"].float()
        out = self(images, intrinsics)
        loss_batch = {
            "images": images.float(),
            "depth": out.depth,
            "conf": out.conf,
            "poses": out.poses,
            "intrinsics": intrinsics,
            "pred_intrinsics": out.intrinsics,
        }
        if self.uses_reverse_pass:
            from gpa_adapt.losses import reverse_window_poses

            loss_batch["poses_reverse"] = reverse_window_poses(self(images.flip(1), intrinsics).poses)
        return self.loss_fn(loss_batch)

    @property
    def uses_reverse_pass(self) -> bool:
        """Whether the loss reads poses predicted on the time-reversed window (SE(3) cycle term)."""
        return "cycle" in self.loss_fn.terms

    def _finite_everywhere(self, total: Tensor) -> bool:
        bad = (~torch.isfinite(total.detach())).float().reshape(1)
        trainer = self._trainer
        if trainer is not None and trainer.world_size > 1:
            bad = trainer.strategy.reduce(bad, reduce_op="sum")
        return bool(bad.item() == 0)

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor | None:
        """One window batch: forward, GPA loss, logs; a non-finite loss skips the step (all ranks)."""
        result = self._loss(batch)
        batch_size = batch["images"].shape[0]
        if not self._finite_everywhere(result.total):
            self.skipped_steps += 1
            self.log("train/skipped_steps", float(self.skipped_steps), batch_size=batch_size, sync_dist=False)
            return None
        self.log("train/loss", result.total.detach(), prog_bar=True, batch_size=batch_size)
        for name, value in result.parts.items():
            self.log(f"train/{name}", _scalar(value), batch_size=batch_size)
        self.log("train/skipped_steps", float(self.skipped_steps), batch_size=batch_size)
        return result.total

    def on_before_optimizer_step(self, optimizer: torch.optim.Optimizer) -> None:
        """A non-finite gradient (with a finite loss) also skips the step: gradients are dropped, counted."""
        grads = [p.grad for p in self.model.parameters() if p.grad is not None]
        if grads and not bool(torch.isfinite(torch.stack(torch._foreach_norm(grads))).all()):
            for param in self.model.parameters():
                param.grad = None
            self.skipped_steps += 1

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        """The same objective on validation windows, logged under ``val/``."""
        result = self._loss(batch)
        batch_size = batch["images"].shape[0]
        self.log("val/loss", result.total.detach(), prog_bar=True, batch_size=batch_size, sync_dist=True)
        for name, value in result.parts.items():
            self.log(f"val/{name}", _scalar(value), batch_size=batch_size, sync_dist=True)
        return result.total

    def configure_optimizers(self) -> dict[str, Any]:
        """AdamW over the trainable parameters (per-group learning rates), warm-up then cosine per step."""
        opt = self.recipe.optim
        named = [(n, p) for n, p in self.model.named_parameters() if p.requires_grad]
        if not named:
            raise ConfigError("recipe key freeze.train leaves no trainable parameter")
        groups: list[dict[str, Any]] = []
        taken: set[str] = set()
        for i, group in enumerate(opt.groups):
            every = [n for n, _ in self.model.named_parameters()]
            matched = select_parameters(every, group.params, f"optim.groups[{i}].params")
            names = (matched & {n for n, _ in named}) - taken  # frozen matches are simply not optimised
            taken |= names
            params = [p for n, p in named if n in names]
            if params:
                wd = opt.weight_decay if group.weight_decay is None else group.weight_decay
                groups.append(
                    {"params": params, "lr": opt.lr * group.lr_scale, "weight_decay": wd, "name": f"group{i}"}
                )
        rest = [p for n, p in named if n not in taken]
        if rest:
            groups.append({"params": rest, "lr": opt.lr, "weight_decay": opt.weight_decay, "name": "default"})
        optimizer = torch.optim.AdamW(groups, lr=opt.lr, betas=tuple(opt.betas), eps=opt.eps)
        total = self._total_steps()
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda step: warmup_cosine(step, opt.warmup_steps, total, opt.min_lr_ratio)
        )
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def _total_steps(self) -> int:
        trainer = self._trainer
        if trainer is not None and trainer.max_steps and trainer.max_steps > 0:
            return int(trainer.max_steps)
        if trainer is not None:
            with contextlib.suppress(Exception):
                return max(int(trainer.estimated_stepping_batches), 1)
        return 1000

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Keep the skipped-step counter and the CPU random state across ``--resume``.

        The random state (used e.g. by the auto-mask's tie-breaking noise) makes a resumed run
        continue exactly like an uninterrupted one.
        """
        checkpoint["gpa_adapt"] = {
            "skipped_steps": self.skipped_steps,
            "cpu_rng_state": torch.get_rng_state(),
        }

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Restore the skipped-step counter and the random state."""
        state = checkpoint.get("gpa_adapt", {})
        self.skipped_steps = int(state.get("skipped_steps", 0))
        if isinstance(state.get("cpu_rng_state"), Tensor):
            torch.set_rng_state(state["cpu_rng_state"])

    # ------------------------------------------------------------------ export

    def export(self, path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
        """Write the adapted network as safetensors (keys as VGGT's, recipe and config in metadata).

        The file is written next to its destination under a temporary name and renamed, so a
        crash never leaves a half-written checkpoint; an existing file is kept unless ``overwrite``.
        """
        from safetensors.torch import save_file

        target = Path(path)
        if target.exists() and not overwrite:
            raise CheckpointError(
                f"{target} already exists; pass overwrite=True (or --overwrite) to replace it"
            )
        target.parent.mkdir(parents=True, exist_ok=True)
        tensors = {
            k: v.detach().to("cpu", torch.float32).contiguous() for k, v in self.model.state_dict().items()
        }
        metadata = {
            "format": "pt",
            CONFIG_METADATA_KEY: json.dumps(self.model.config.to_dict()),
            RECIPE_METADATA_KEY: json.dumps(recipe_to_dict(self.recipe)),
        }
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
        os.close(fd)
        try:
            save_file(tensors, tmp_name, metadata=metadata)
            os.replace(tmp_name, target)
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp_name)
        return target

    @classmethod
    def from_exported(cls, path: str | os.PathLike[str], recipe: Any = None) -> GPAModule:
        """A module around an exported (or any) checkpoint, read as-is: recipe from its metadata."""
        from gpa_adapt.backbone import load_backbone

        network = load_backbone(Path(path), heads=_GPA_HEADS)
        if recipe is None:
            recipe = read_embedded_recipe(path)
        return cls(recipe, model=network)


def read_embedded_recipe(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The recipe stored in an exported checkpoint's metadata, or None for other files."""
    if Path(path).suffix != ".safetensors":
        return None
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata() or {}
    except (OSError, ValueError) as err:
        raise CheckpointError(f"cannot read {path}: {err}") from None
    text = metadata.get(RECIPE_METADATA_KEY)
    return json.loads(text) if text else None


def warmup_cosine(step: int, warmup: int, total: int, min_ratio: float) -> float:
    """LR factor: linear from ``1/(warmup+1)`` to 1 over ``warmup`` steps, then cosine to ``min_ratio``."""
    if warmup > 0 and step < warmup:
        return (step + 1) / (warmup + 1)
    span = max(total - warmup, 1)
    progress = min(max(step - warmup, 0) / span, 1.0)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def _scalar(value: Any) -> Tensor:
    return value.detach().float() if isinstance(value, Tensor) else torch.tensor(float(value))


def _nest(dotted: dict[str, Any]) -> dict[str, Any]:
    nested: dict[str, Any] = {}
    for key, value in dotted.items():
        node = nested
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return nested


def _data_aspect(recipe: Recipe) -> float:
    size = recipe.data.get("resize") if isinstance(recipe.data, dict) else None
    if isinstance(size, list | tuple) and len(size) == 2 and size[1]:
        return float(size[0]) / float(size[1])
    return 1.0


def iter_trainable(module: GPAModule) -> Iterator[tuple[str, nn.Parameter]]:
    """``(name, parameter)`` of the parameters the recipe trains."""
    for name, param in module.model.named_parameters():
        if param.requires_grad:
            yield name, param
