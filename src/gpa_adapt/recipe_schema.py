"""The recipe schema: one typed dataclass per section (what ``gpa_adapt.recipe`` validates against).

Sections: ``backbone`` (where the network comes from, Table II re-initialisation), ``heads`` (how the
heads are read), ``freeze`` (trainable set), ``optim``, ``loss`` (checked by ``GPALoss``), ``data``
(training windows), ``eval`` (target sequences, baselines) and ``trainer`` (``lightning.Trainer``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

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
]

#: Table II of the paper as re-initialisation choices: module-name globs drawn fresh before training.
INIT_MODES: dict[str, tuple[str, ...]] = {
    "full": (),
    "heads": ("camera_head", "depth_head"),
    "attention": ("aggregator.frame_blocks", "aggregator.global_blocks"),
    "dino": (
        "aggregator.frame_blocks",
        "aggregator.global_blocks",
        "aggregator.camera_token",
        "aggregator.register_token",
        "camera_head",
        "depth_head",
    ),
}


@dataclass
class BackboneSection:
    """Where the network comes from and which parts start fresh.

    ``source``: a checkpoint path (safetensors or ``.pt`` state dict), ``"demo"`` (the packaged tiny
    checkpoint pre-trained on clear synthetic streets) or ``"preset:<name>"`` (random weights of a
    :meth:`VGGTConfig.preset`). ``init``: one of :data:`INIT_MODES` (``heads`` = the paper's best,
    "w/o Heads"); ``reinit`` replaces the mode's globs when given.
    """

    source: str = "demo"
    init: str = "heads"
    reinit: list[str] | None = None
    strict: bool = True


@dataclass
class HeadsSection:
    """How the camera/depth outputs are read (``mode: gpa`` or VGGT's own ``mode: vggt``).

    ``depth_reading`` is how the GPA depth branch reads the depth head: ``monodepth2`` (the paper's
    normalised inverse depth, for fresh heads), ``vggt`` (the head's own depth, clamped: a
    pretrained head keeps the depth it was trained to give) or ``auto`` (``vggt`` with
    ``backbone.init: full``, else ``monodepth2``; resolved when the recipe is loaded);
    ``min_depth``/``max_depth`` bound either reading (network units); ``focal_range`` bounds the
    predicted focal lengths to ``f_data * (1 ± range)`` (log-symmetric); ``principal_range`` bounds
    the principal point to ``c_data ± range * (W, H)``; ``init_fov_deg`` is the horizontal field of
    view a fresh camera head starts at.
    """

    mode: str = "gpa"
    depth_reading: str = "auto"
    min_depth: float = 0.1
    max_depth: float = 100.0
    focal_range: float = 0.25
    principal_range: float = 0.05
    init_fov_deg: float = 60.0


@dataclass
class FreezeSection:
    """Trainable set: parameter-name globs in ``train`` minus those in ``freeze``.

    A glob matches a parameter name or any module above it (``camera_head`` covers
    ``camera_head.*``). Every glob must match something.
    """

    train: list[str] = field(
        default_factory=lambda: [
            "aggregator.frame_blocks.*",
            "aggregator.global_blocks.*",
            "camera_head",
            "depth_head",
        ]
    )
    freeze: list[str] = field(default_factory=list)


@dataclass
class ParamGroupSection:
    """An optimizer group: the trainable parameters matched by ``params`` get ``lr_scale * optim.lr``."""

    params: list[str] = field(default_factory=list)
    lr_scale: float = 1.0
    weight_decay: float | None = None


@dataclass
class OptimSection:
    """AdamW with linear warm-up then cosine decay to ``min_lr_ratio * lr`` at ``trainer.max_steps``.

    Parameters that ``backbone.init`` draws afresh form their own group at ``fresh_lr_scale * lr``;
    for the first ``fresh_warmup_steps`` steps only they learn (every other group's rate is 0), so
    that fresh heads are fitted to the pretrained features before the features move under them.
    """

    lr: float = 1e-4
    weight_decay: float = 0.01
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    eps: float = 1e-8
    warmup_steps: int = 0
    min_lr_ratio: float = 0.01
    groups: list[ParamGroupSection] = field(default_factory=list)
    fresh_lr_scale: float = 1.0
    fresh_warmup_steps: int = 0
    activation_checkpointing: bool = False


@dataclass
class DataSection:
    """Training (and validation) windows: the arguments of :class:`gpa_adapt.data.VideoWindowDataModule`.

    ``train`` / ``val`` / ``predict``: sequence specs (``kitti:/data/07``, ``synth:snow?seed=7``, a
    mapping with ``path``); ``window``: frames per window S; ``resize``: ``[H, W]``, ``keep_aspect``
    or None; ``seed``: window draws and augmentation (None: the recipe's ``seed``).
    ``loss_scale``: the photometric loss runs at ``loss_scale`` x ``resize`` (frames are loaded at
    that size; the network sees them area-downsampled to ``resize`` and its depth and confidence are
    upsampled to the loss), so a small network input still gets a fine-grained training signal.
    """

    train: Any = field(default_factory=list)
    val: Any = field(default_factory=list)
    predict: Any = field(default_factory=list)
    window: int = 10
    step: int = 1
    stride: int | None = None
    resize: Any = field(default_factory=lambda: [518, 518])
    mode: str = "resize"
    loss_scale: int = 1
    batch_size: int = 1
    windows_per_epoch: int = 1000
    augment: Any = True
    seed: int | None = None
    num_workers: int = 0
    pin_memory: bool | None = None
    open_options: dict[str, Any] = field(default_factory=dict)

    def loaded_size(self) -> Any:
        """The size training windows are loaded at: ``resize`` times ``loss_scale`` (or ``resize``)."""
        if isinstance(self.resize, list | tuple):
            return tuple(int(v) * int(self.loss_scale) for v in self.resize)
        return self.resize


@dataclass
class TrainerSection:
    """``lightning.Trainer`` arguments; unset (None) ones keep Lightning's defaults.

    The common arguments are typed fields; any other ``Trainer`` argument may be written in the
    section too (it is checked against ``Trainer``'s signature and kept under ``options``).
    ``checkpoint_every_n_steps`` (gpa-adapt's own) also keeps a numbered checkpoint every N steps
    besides ``last.ckpt``.
    """

    max_steps: int | None = None
    max_epochs: int | None = None
    precision: str | None = None
    accelerator: str | None = None
    devices: Any = None
    strategy: Any = None
    num_nodes: int | None = None
    gradient_clip_val: float | None = None
    accumulate_grad_batches: int | None = None
    log_every_n_steps: int | None = None
    val_check_interval: Any = None
    check_val_every_n_epoch: int | None = None
    limit_train_batches: Any = None
    limit_val_batches: Any = None
    num_sanity_val_steps: int | None = None
    enable_progress_bar: bool | None = None
    enable_model_summary: bool | None = None
    logger: bool | None = None
    deterministic: Any = None
    benchmark: bool | None = None
    checkpoint_every_n_steps: int = 0
    options: dict[str, Any] = field(default_factory=dict)

    def trainer_kwargs(self) -> dict[str, Any]:
        """The keyword arguments for ``lightning.Trainer`` (set fields and ``options``)."""
        skip = {"options", "checkpoint_every_n_steps", "logger"}
        kwargs = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name not in skip and getattr(self, f.name) is not None
        }
        return {**kwargs, **self.options}


@dataclass
class EvalSection:
    """Target sequences with ground truth, evaluated before and after adaptation (``fit``).

    ``baselines``: trajectories scored next to the network's (``constant_velocity``, ``opencv_vo``).
    Sequences with ground-truth depth are also scored for depth
    (:func:`gpa_adapt.metrics.depth_errors`): ``depth_scaling`` (``median`` per frame, ``sequence``,
    ``none``), ``depth_crop`` (None, ``garg``, ``eigen``), ``depth_max`` (metres; ``depth_min`` 1e-3).
    """

    sequences: list[str] = field(default_factory=list)
    window: int = 10
    overlap: int = 1
    align: str = "sim3"
    resize: list[int] | None = None
    before: bool = True
    plot: bool = True
    baselines: list[str] = field(default_factory=lambda: ["constant_velocity", "opencv_vo"])
    depth_scaling: str = "median"
    depth_crop: str | None = None
    depth_max: float = 80.0


@dataclass
class Recipe:
    """A whole run. ``loss``, ``data`` and ``trainer`` are checked by the components they configure."""

    seed: int = 0
    # CPU threads torch may use (None: torch's default). Results of a run are reproducible for a
    # given thread count; the demo pins 1 so its numbers are the same on every machine.
    threads: int | None = None
    backbone: BackboneSection = field(default_factory=BackboneSection)
    heads: HeadsSection = field(default_factory=HeadsSection)
    freeze: FreezeSection = field(default_factory=FreezeSection)
    optim: OptimSection = field(default_factory=OptimSection)
    loss: dict[str, Any] = field(default_factory=dict)
    data: DataSection = field(default_factory=DataSection)
    eval: EvalSection = field(default_factory=EvalSection)
    trainer: TrainerSection = field(default_factory=TrainerSection)
