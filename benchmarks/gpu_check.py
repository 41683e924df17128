"""One-shot GPU check: VGGT-1B (random weights) inference FPS and training-step time / peak memory.

* Inference: windows of ``S = 10, 100, 200`` frames at 518x154 and ``S = 10`` at 518x518 (W x H),
  bf16 autocast, with and without token merging; FPS = frames per second after warm-up
  (``torch.cuda.synchronize``); peak = ``torch.cuda.max_memory_allocated`` of the timed windows,
  next to :func:`gpa_adapt.plan_inference.plan_inference_memory`'s peak (which models the unmerged
  lean path; merging shrinks attention, not the stored layers).
* Training: one AdamW(fused) step on camera + depth heads, heads + global blocks, and everything
  (with and without activation checkpointing), loss = the GPA objective (``GPALoss``) on the
  network's own depth / poses / intrinsics (a depth + pose surrogate if it is unavailable; the
  table says which), next to :func:`gpa_adapt.plan.plan_memory`'s ``peak``; then the ``kitti``
  recipe's own step at S = 10, 518x518 and 154x518 (bf16-mixed): ``GPAModule`` under Lightning
  with the recipe's trainable set, optimizer groups, checkpointing and clipping on a rendered
  sequence (:func:`recipe_step`), next to ``gpa-adapt plan --recipe kitti --preset vggt-1b`` for
  the same overrides. Peak = ``torch.cuda.max_memory_allocated`` of the steady-state steps.

    python benchmarks/gpu_check.py                         # CUDA, VGGT-1B (a few minutes on an H100)
    python benchmarks/gpu_check.py --device cpu --smoke    # tiny preset, logic check on CPU (seconds)
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import time
from pathlib import Path

import torch
from lightning.pytorch.callbacks import Callback

from gpa_adapt.adapt.params import trainable_parameters
from gpa_adapt.backbone import VGGTConfig, build_vggt, pose_encoding_to_extri_intri
from gpa_adapt.backbone.merging import enable_token_merging
from gpa_adapt.plan import plan_inference_memory, plan_memory
from gpa_adapt.recipe import load_recipe

HEADS = ["camera_head*", "depth_head*"]
TRAINABLE_SETS = {
    "heads": HEADS,
    "heads+global": ["aggregator.global_blocks.*", *HEADS],
    "full": ["*"],
}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _autocast(device: torch.device, enabled: bool):
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


def inference_fps(model, device, hw, frames, merging, bf16, iters) -> dict:
    """Frames per second of windowed no-grad inference (camera + depth heads)."""
    images = torch.rand(1, frames, 3, *hw, device=device)
    handle = enable_token_merging(model, ratio=0.5) if merging else None
    try:
        with torch.no_grad(), _autocast(device, bf16):
            model(images)
            _sync(device)
            if device.type == "cuda":
                torch.cuda.reset_peak_memory_stats(device)
            start = time.perf_counter()
            for _ in range(iters):
                model(images)
            _sync(device)
        seconds = (time.perf_counter() - start) / iters
    finally:
        if handle is not None:
            handle.remove()
    peak = torch.cuda.max_memory_allocated(device) if device.type == "cuda" else None
    return {"fps": frames / seconds, "window_s": seconds, "peak_bytes": peak}


def _gpa_loss():
    try:
        from gpa_adapt.geometry.se3 import se3_inverse
        from gpa_adapt.losses import GPALoss

        return GPALoss(), se3_inverse
    except Exception:  # the surrogate keeps the check useful if the objective cannot be built
        return None, None


def known_intrinsics(hw: tuple[int, int], device: torch.device) -> torch.Tensor:
    """Dataset-style intrinsics ``(1, 3, 3)``: focal 0.9 W, principal point at the centre."""
    height, width = hw
    K = torch.tensor([[0.9 * width, 0.0, (width - 1) / 2], [0.0, 0.9 * width, (height - 1) / 2], [0, 0, 1]])
    return K[None].to(device)


def step_loss(model, images, loss_fn, se3_inverse) -> torch.Tensor:
    """GPA objective on the network's own depth and poses (or a depth + pose surrogate).

    The warps use known intrinsics, as in training on a calibrated dataset: a random network's
    field of view can be 0, i.e. an infinite focal length.
    """
    out = model(images)
    depth = out["depth"][..., 0]
    if loss_fn is None:
        return depth.mean() + out["pose_enc"].square().mean()
    w2c, _ = pose_encoding_to_extri_intri(out["pose_enc"], tuple(images.shape[-2:]))
    K = known_intrinsics(tuple(images.shape[-2:]), images.device)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], device=w2c.device, dtype=w2c.dtype)
    w2c = torch.cat([w2c, bottom.expand(*w2c.shape[:-2], 1, 4)], dim=-2)
    c2w = se3_inverse(w2c)
    c2w = se3_inverse(c2w[:, :1]) @ c2w  # relative to frame 0
    batch = {"images": images, "depth": depth, "poses": c2w, "intrinsics": K, "conf": out["depth_conf"]}
    return loss_fn(batch).total


def training_step(model, device, hw, frames, trainable, checkpointing, bf16, steps, frozen=()) -> dict:
    """Steady-state time and peak memory of a step (after one warm-up step that creates the states)."""
    names = [name for name, _ in model.named_parameters()]
    chosen = trainable_parameters(names, trainable, frozen) - {"aggregator.patch_embed.mask_token"}
    for name, p in model.named_parameters():
        p.requires_grad_(name in chosen)
    model.train()
    model.aggregator.gradient_checkpointing = checkpointing
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-5, fused=device.type == "cuda")
    loss_fn, se3_inverse = _gpa_loss()
    images = torch.rand(1, frames, 3, *hw, device=device)
    peak = None
    try:
        for i in range(steps + 1):
            if i == 1:
                _sync(device)
                if device.type == "cuda":
                    torch.cuda.reset_peak_memory_stats(device)
                start = time.perf_counter()
            with _autocast(device, bf16):
                loss = step_loss(model, images, loss_fn, se3_inverse)
            loss.backward()
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
        _sync(device)
        seconds = (time.perf_counter() - start) / steps
        if device.type == "cuda":
            peak = torch.cuda.max_memory_allocated(device)
        result = {"step_s": seconds, "peak_bytes": peak, "loss": "GPALoss" if loss_fn else "surrogate"}
    except torch.OutOfMemoryError:
        result = {"step_s": float("nan"), "peak_bytes": None, "loss": "OOM"}
    finally:
        del optimizer
        model.aggregator.gradient_checkpointing = False
        if device.type == "cuda":
            torch.cuda.empty_cache()
    return result


def _recipe_overrides(preset, hw, window, device, precision) -> list[str]:
    """The kitti recipe at ``hw`` on a rendered sequence: only data, device and precision change."""
    h, w = hw
    return [
        f"backbone.source=preset:{preset}",
        f"data.train=[synth:urban?frames={window + 2}&seed=5&size={h}x{w}]",
        f"data.resize=[{h},{w}]",
        f"data.window={window}",
        "data.num_workers=0",
        "eval.sequences=[]",
        f"trainer.precision={precision}",
        f"trainer.accelerator={'gpu' if device.type == 'cuda' else 'cpu'}",
        "trainer.devices=1",
    ]


class _StepTimer(Callback):
    """Lightning callback: seconds and peak allocated bytes of every step after the first."""

    def __init__(self, device: torch.device) -> None:
        super().__init__()
        self.device = device
        self.seconds: list[float] = []
        self.losses: list[float] = []
        self.peak: int | None = None
        self._start = 0.0

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        _sync(self.device)
        if batch_idx == 1 and self.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(self.device)
        self._start = time.perf_counter()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        _sync(self.device)
        if batch_idx >= 1:
            self.seconds.append(time.perf_counter() - self._start)
        self.losses.append(float(outputs["loss"]))
        if self.device.type == "cuda":
            self.peak = torch.cuda.max_memory_allocated(self.device)


def recipe_step(overrides: list[str], device: torch.device, steps: int) -> dict:
    """The ``kitti`` recipe's own training step: ``GPAModule`` (GPA loss, its heads, its optimizer
    groups, activation checkpointing) under Lightning with the recipe's precision and clipping.

    Peak = ``torch.cuda.max_memory_allocated`` of the steps after the first (the optimizer state
    exists), next to ``gpa-adapt plan`` of the same overrides (``plan_recipe``). No checkpoint is
    written (an 11 GB ``last.ckpt`` would cost more time than the steps).
    """
    import lightning as L

    from gpa_adapt.adapt import GPAModule
    from gpa_adapt.adapt.run import SequenceCache, build_datamodule
    from gpa_adapt.plan_fit import plan_recipe
    from gpa_adapt.precision import run_precision

    recipe = load_recipe("kitti", overrides)
    plan = plan_recipe(recipe)
    timer = _StepTimer(device)
    kwargs = recipe.trainer.trainer_kwargs()
    kwargs.update(
        max_steps=steps,
        precision=run_precision(recipe.trainer)[0],
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
    )
    torch.manual_seed(0)
    try:
        module = GPAModule.from_backbone(recipe.backbone.source, recipe)
        L.Trainer(callbacks=[timer], **kwargs).fit(
            module, datamodule=build_datamodule(recipe, SequenceCache())
        )
        result = {
            "step_s": sum(timer.seconds) / max(len(timer.seconds), 1),
            "peak_bytes": timer.peak,
            "loss": "GPALoss" if all(map(math.isfinite, timer.losses)) else "non-finite",
        }
    except torch.OutOfMemoryError:
        result = {"step_s": float("nan"), "peak_bytes": None, "loss": "OOM"}
    finally:
        if device.type == "cuda":
            torch.cuda.empty_cache()
    return {
        **result,
        "plan_peak_bytes": plan.peak,
        "plan_total_bytes": plan.total,
        "precision": plan.precision,
    }


def _write(path: str | None, rows: list[dict]) -> None:
    """The rows so far as JSON (written after every case, so a cut-off run keeps what it measured)."""
    if path:
        Path(path).write_text(json.dumps(rows, indent=1))


def _reset_grad_flags(model) -> None:
    for p in model.parameters():
        p.requires_grad_(True)


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument(
        "--smoke", "--quick", action="store_true", help="tiny preset and tiny images (logic check)"
    )
    parser.add_argument("--out", default=None, help="write the rows as JSON here")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(1)  # a logic check; more threads only add contention on a shared CPU
    bf16 = device.type == "cuda"
    precision = "bf16-mixed" if bf16 else "32-true"
    recipe = load_recipe("kitti")
    if args.smoke:
        preset = "tiny"
        inference = [((28, 42), 2), ((28, 42), 6), ((42, 42), 2)]
        frames, iters, steps, train_hw = 4, 1, 1, (28, 42)
        recipe_window, recipe_sizes = 4, [(42, 42), (28, 42)]
    else:
        preset = "vggt-1b"
        inference = [((154, 518), 10), ((154, 518), 100), ((154, 518), 200), ((518, 518), 10)]
        frames, iters, steps, train_hw = 10, 3, 2, (154, 518)
        recipe_window, recipe_sizes = int(recipe.data.window), [(518, 518), (154, 518)]
    config = VGGTConfig.preset(preset).with_heads(["camera", "depth"])
    torch.manual_seed(0)
    with torch.device(device):
        model = build_vggt(config).eval()
    rows: list[dict] = []
    for hw, window in inference:
        plan = plan_inference_memory(config, window, hw, "bf16" if bf16 else "fp32")
        for merging in (False, True):
            try:
                r = inference_fps(model, device, hw, window, merging, bf16, iters)
            except torch.OutOfMemoryError:
                r = {"fps": float("nan"), "window_s": float("nan"), "peak_bytes": None}
            if device.type == "cuda":
                torch.cuda.empty_cache()
            rows.append(
                {
                    "kind": "inference",
                    "image": f"{hw[1]}x{hw[0]}",
                    "frames": window,
                    "merging": merging,
                    **r,
                    "plan_peak_bytes": plan.peak,
                }
            )
            print(f"inference {hw[1]}x{hw[0]} S={window} merging={merging}: {r['fps']:.1f} FPS", flush=True)
    cases = [(name, trainable, False) for name, trainable in TRAINABLE_SETS.items()]
    cases.append(("full", TRAINABLE_SETS["full"], True))
    for name, trainable, checkpointing in cases:
        r = training_step(model, device, train_hw, frames, trainable, checkpointing, bf16, steps)
        plan = plan_memory(
            config,
            trainable,
            window=frames,
            image_hw=train_hw,
            precision=precision,
            checkpointing=checkpointing,
        )
        rows.append(
            {
                "kind": "train",
                "trainable": name,
                "checkpointing": checkpointing,
                "image": f"{train_hw[1]}x{train_hw[0]}",
                "frames": frames,
                **r,
                "plan_peak_bytes": plan.peak,
                "plan_total_bytes": plan.total,
            }
        )
        print(f"train {name} ckpt={checkpointing}: {r['step_s']:.3f} s ({r['loss']})", flush=True)
    _reset_grad_flags(model)
    del model  # the recipe steps build their own network; its peak must not count this one
    if device.type == "cuda":
        torch.cuda.empty_cache()
    for hw in recipe_sizes:
        r = recipe_step(_recipe_overrides(preset, hw, recipe_window, device, precision), device, steps + 1)
        rows.append(
            {
                "kind": "train",
                "trainable": "kitti recipe",
                "checkpointing": True,
                "image": f"{hw[1]}x{hw[0]}",
                "frames": recipe_window,
                **r,
            }
        )
        print(f"train kitti recipe {hw[1]}x{hw[0]}: {r['step_s']:.3f} s ({r['loss']})", flush=True)
        _write(args.out, rows)
    _write(args.out, rows)
    gib = 2**30
    print(f"\ndevice: {torch.cuda.get_device_name(device) if device.type == 'cuda' else 'cpu'}, {precision}")
    print(f"{'inference':<28}{'FPS':>8}{'window s':>10}{'peak GiB':>10}{'plan GiB':>10}")
    for r in (r for r in rows if r["kind"] == "inference"):
        peak = f"{r['peak_bytes'] / gib:.2f}" if r["peak_bytes"] else "n/a"
        label = f"{r['image']} S={r['frames']}" + (" merged" if r["merging"] else "")
        print(
            f"{label:<28}{r['fps']:>8.1f}{r['window_s']:>10.3f}{peak:>10}{r['plan_peak_bytes'] / gib:>10.2f}"
        )
    print(f"{'training step':<34}{'step s':>8}{'peak GiB':>10}{'plan GiB':>10}  loss")
    for r in (r for r in rows if r["kind"] == "train"):
        label = f"{r['trainable']}{' +ckpt' if r['checkpointing'] else ''} {r['image']} S={r['frames']}"
        peak = f"{r['peak_bytes'] / gib:.2f}" if r["peak_bytes"] else "n/a"
        print(f"{label:<34}{r['step_s']:>8.3f}{peak:>10}{r['plan_peak_bytes'] / gib:>10.2f}  {r['loss']}")
    return rows


if __name__ == "__main__":
    main()
