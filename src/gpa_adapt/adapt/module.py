"""``GPAModule``: the Lightning module that adapts a VGGT-compatible network self-supervised.

Forward, steps and hooks only; the parts live next to it: :mod:`~gpa_adapt.adapt.network` (loading,
heads, re-initialisation), :mod:`~gpa_adapt.adapt.params` (which parameters train),
:mod:`~gpa_adapt.adapt.heads` (how the heads are read), :mod:`~gpa_adapt.adapt.optim` (AdamW and
schedule), :mod:`~gpa_adapt.adapt.export` (safetensors with the recipe embedded).
"""

from __future__ import annotations

import contextlib
import os
import warnings
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch import Tensor, nn

from gpa_adapt.adapt.export import export_network, read_embedded_recipe
from gpa_adapt.adapt.heads import BranchOutput, read_heads
from gpa_adapt.adapt.network import camera_depth_view, load_network, prepare_network
from gpa_adapt.adapt.optim import build_optimizer
from gpa_adapt.adapt.params import frozen_modules, trainable_parameters
from gpa_adapt.backbone import VGGT, VGGTConfig, build_vggt
from gpa_adapt.errors import CheckpointError, ConfigError, DataError
from gpa_adapt.geometry.intrinsics import resize_intrinsics
from gpa_adapt.losses import GPALoss, reverse_window_poses
from gpa_adapt.recipe import Recipe, load_recipe, recipe_to_dict

__all__ = ["GPAModule", "downsample_window", "upsample_map"]


def downsample_window(images: Tensor, intrinsics: Tensor, scale: int) -> tuple[Tensor, Tensor]:
    """Windows ``(B, S, 3, H, W)`` and their K ``(B, 3, 3)`` area-downsampled by an integer ``scale``.

    What the network sees when the loss runs at ``data.loss_scale`` times its input: the frames the
    loader would have made at ``data.resize``, with K resized exactly. ``scale`` 1 returns the inputs.
    """
    if scale == 1:
        return images, intrinsics
    b, s, c, h, w = images.shape
    if h % scale or w % scale:
        raise DataError(f"data.loss_scale={scale} needs windows whose size is a multiple of it, got {h}x{w}")
    net_hw = (h // scale, w // scale)
    small = torch.nn.functional.interpolate(images.reshape(b * s, c, h, w).float(), size=net_hw, mode="area")
    return small.reshape(b, s, c, *net_hw).to(images.dtype), resize_intrinsics(intrinsics, (h, w), net_hw)


def upsample_map(values: Tensor, size: tuple[int, int]) -> Tensor:
    """Per-pixel maps ``(B, S, h, w)`` bilinearly resized to ``size`` = (H, W) (unchanged if equal)."""
    if tuple(values.shape[-2:]) == tuple(size):
        return values
    b, s = values.shape[:2]
    flat = torch.nn.functional.interpolate(
        values.reshape(b * s, 1, *values.shape[-2:]), size=size, mode="bilinear", align_corners=False
    )
    return flat.reshape(b, s, *size)


# Frozen modules are in eval mode on purpose (see GPAModule.train); Lightning warns about it at fit start.
warnings.filterwarnings("ignore", message=r"Found \d+ module\(s\) in eval mode at the start of training")


class GPAModule(L.LightningModule):
    """Self-supervised GPA adaptation of a VGGT-compatible network.

    Build it with :meth:`from_backbone` (checkpoint or module plus a recipe); the plain constructor
    is what :meth:`load_from_checkpoint` uses and takes the network as it is (no re-initialisation).
    The module never changes the structure of a network it is given (heads it does not use are left
    out through a view).

    Args:
        recipe: a recipe name, path, mapping or :class:`~gpa_adapt.recipe.Recipe` (default ``base``).
        vggt_config: the network's :class:`VGGTConfig` as a dict; only needed without ``model``.
        model: the network; a random one is built from ``vggt_config`` when omitted.
    """

    def __init__(
        self,
        recipe: str | dict[str, Any] | Recipe | None = None,
        vggt_config: dict[str, Any] | None = None,
        model: nn.Module | None = None,
    ) -> None:
        super().__init__()
        self.recipe: Recipe = (
            recipe if isinstance(recipe, Recipe) else load_recipe(recipe, check_components=False)
        )
        if model is None:
            if vggt_config is None:
                raise ConfigError("GPAModule needs a model or a vggt_config")
            model = build_vggt(VGGTConfig.from_dict(vggt_config))
        model = camera_depth_view(model)
        if getattr(model, "camera_head", None) is None or getattr(model, "depth_head", None) is None:
            raise CheckpointError("the network needs a camera head and a depth head for GPA adaptation")
        self.model: VGGT = model
        self.save_hyperparameters(
            {"recipe": recipe_to_dict(self.recipe), "vggt_config": model.config.to_dict()}, logger=False
        )
        self.loss_fn = GPALoss.from_config(dict(self.recipe.loss)) if self.recipe.loss else GPALoss()
        self.skipped_steps = 0
        self.reinitialised: list[str] = []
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
        ``"demo"`` or ``"preset:<name>"``. ``overrides`` are recipe keys with ``__`` for dots
        (``optim__lr=1e-5``) or dotted strings via ``**{"optim.lr": 1e-5}``.
        """
        dotted = [f"{key.replace('__', '.')}={value}" for key, value in overrides.items()]
        recipe_obj = load_recipe(
            str(recipe) if isinstance(recipe, os.PathLike) else recipe, dotted, check_components=False
        )
        network, fresh = prepare_network(
            load_network(source, strict=recipe_obj.backbone.strict, seed=recipe_obj.seed), recipe_obj
        )
        module = cls(recipe_obj, model=network)
        module.reinitialised = fresh
        return module

    @classmethod
    def from_exported(cls, path: str | os.PathLike[str], recipe: Any = None) -> GPAModule:
        """A module around an exported (or any) checkpoint, read as-is; recipe from its metadata."""
        if recipe is None:
            recipe = read_embedded_recipe(path)
        return cls(recipe, model=load_network(Path(path)))

    def apply_freeze(self) -> None:
        """Set ``requires_grad`` from the recipe's ``freeze`` globs; frozen modules go to eval mode."""
        names = [n for n, _ in self.model.named_parameters()]
        trainable = trainable_parameters(names, self.recipe.freeze.train, self.recipe.freeze.freeze)
        for name, param in self.model.named_parameters():
            param.requires_grad_(name in trainable)
        self.trainable_names = sorted(trainable)
        self._frozen = frozen_modules(self.model)
        for module in self._frozen:
            module.eval()

    def train(self, mode: bool = True) -> GPAModule:
        """Like ``nn.Module.train`` but frozen modules stay in eval mode (no dropout, fixed statistics)."""
        super().train(mode)
        for module in self._frozen:
            module.eval()
        return self

    # ------------------------------------------------------------------ forward

    def forward(self, images: Tensor, intrinsics: Tensor | None = None) -> BranchOutput:
        """Predictions for windows ``images (B, S, 3, H, W)`` with data-set K ``(B, 3, 3)``.

        The heads are read as GPA branches or as VGGT reads them, per ``heads.mode``
        (:func:`~gpa_adapt.adapt.heads.read_heads`).
        """
        if images.dim() != 5 or images.shape[2] != 3:
            raise DataError(f"images must be (B, S, 3, H, W), got shape {tuple(images.shape)}")
        outputs = self.model(images)
        return read_heads(outputs, tuple(images.shape[-2:]), intrinsics, self.recipe.heads)

    @torch.no_grad()
    def predict_window(self, images: Tensor, intrinsics: Tensor | None = None) -> Any:
        """One window ``(S, 3, H, W)`` (K ``(3, 3)`` of those pixels) -> ``WindowPrediction``.

        In GPA mode without ``intrinsics`` the prediction carries no K, so that
        :func:`~gpa_adapt.inference.predict_trajectory` uses the window's own (data set) K. The
        network runs in the recipe's ``trainer.precision`` (bf16 autocast for ``bf16-mixed``, the
        hardware's choice for ``auto``; :func:`gpa_adapt.precision.inference_autocast`).
        """
        from gpa_adapt.inference import WindowPrediction
        from gpa_adapt.precision import inference_autocast

        was_training = self.training
        self.eval()
        try:
            param = next(self.model.parameters())
            batch_K = None if intrinsics is None else intrinsics[None].to(param.device, torch.float32)
            batch = images[None].to(param.device, torch.float32)
            with inference_autocast(self.recipe.trainer.precision, param.device):
                outputs = self.model(batch)  # autocast for the network only, the heads are read in fp32
            out = read_heads(outputs, tuple(batch.shape[-2:]), batch_K, self.recipe.heads)
        finally:
            self.train(was_training)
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
        net_images, net_intrinsics = self._network_input(images, intrinsics)
        out = self(net_images, net_intrinsics)
        loss_hw = tuple(images.shape[-2:])
        loss_batch = {
            "images": images.float(),
            "depth": upsample_map(out.depth, loss_hw),
            "conf": upsample_map(out.conf, loss_hw),
            "poses": out.poses,
            "intrinsics": intrinsics,
            "pred_intrinsics": resize_intrinsics(out.intrinsics, tuple(net_images.shape[-2:]), loss_hw),
        }
        if "poses_reverse" in getattr(self.loss_fn, "requires", ()):
            loss_batch["poses_reverse"] = reverse_window_poses(self(net_images.flip(1), net_intrinsics).poses)
        return self.loss_fn(loss_batch)

    def _network_input(self, images: Tensor, intrinsics: Tensor) -> tuple[Tensor, Tensor]:
        """The network's input for windows at the loss size (:func:`downsample_window`)."""
        return downsample_window(images, intrinsics, int(self.recipe.data.loss_scale))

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

    def optimizer_step(
        self, epoch: int, batch_idx: int, optimizer: Any, optimizer_closure: Any = None
    ) -> None:
        """Lightning's step, then the gradients are freed at once.

        Lightning zeroes gradients between the next forward and its backward, so without this the
        previous step's gradients would stay alive through the whole next forward: one extra copy of
        every trainable parameter at the step's peak (3.2 GiB for the ``kitti`` recipe on VGGT-1B).
        """
        super().optimizer_step(epoch, batch_idx, optimizer, optimizer_closure)
        optimizer.zero_grad(set_to_none=True)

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
        return build_optimizer(self.model, self.recipe.optim, self._total_steps(), self.reinitialised)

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
        """Restore the skipped-step counter and the random state.

        The random state is set now and again when the first resumed step starts: Lightning draws
        from the global generator in between (the data loader's base seed), which an uninterrupted
        run did at the start of its epoch instead.
        """
        state = checkpoint.get("gpa_adapt", {})
        self.skipped_steps = int(state.get("skipped_steps", 0))
        if isinstance(state.get("cpu_rng_state"), Tensor):
            torch.set_rng_state(state["cpu_rng_state"])
            self._rng_state_to_restore = state["cpu_rng_state"]

    def on_train_batch_start(self, batch: Any, batch_idx: int) -> None:
        """The first step after a resume starts from the saved random state (see ``on_load_checkpoint``)."""
        saved = getattr(self, "_rng_state_to_restore", None)
        if saved is not None:
            torch.set_rng_state(saved)
            self._rng_state_to_restore = None

    # ------------------------------------------------------------------ export

    def export(self, path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
        """Write the adapted network as safetensors (see :func:`gpa_adapt.adapt.export.export_network`)."""
        return export_network(self.model, self.recipe, path, overwrite=overwrite)


def _scalar(value: Any) -> Tensor:
    return value.detach().float() if isinstance(value, Tensor) else torch.tensor(float(value))
