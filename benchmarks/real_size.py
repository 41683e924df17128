"""Real-size rehearsal: a VGGT-1B-shaped network through fit, resume, export and predict on this CPU,
with peak memory and time next to ``gpa-adapt plan`` for exactly the same recipe overrides.

Phases, each in a fresh process (so each peak is its own; see ``real_size_meter.py`` for how memory
is counted), through the library calls the command line makes:

1. ``checkpoint``: seeded random weights of the whole network (all four heads) in the official
   state-dict layout, written with ``save_backbone`` to a temporary file;
2. ``fit``: the ``kitti`` recipe for 2 optimiser steps on a rendered sequence (fp32): per step the
   tensor peak, RSS, seconds and loss; which trained parameters changed and that frozen ones did not;
3. ``stop`` + ``resume``: the same run stopped by SIGTERM after step 1 (the checkpoint Lightning
   writes then) and resumed to step 2: the adapted weights must equal the uninterrupted run's;
4. ``export``: ``gpa-adapt export`` of the step-2 training checkpoint, loaded back into the official
   layout; its peak memory and size;
5. ``predict``: ``gpa-adapt predict`` on 12 frames with window 4: the peak against
   ``gpa-adapt plan --inference`` for that shape, and the aggregator layers the lean path kept;
6. ``budget``: the longest window that ``plan --memory`` says fits ``--budget``, trained for two
   steps (the second is the steady state: optimizer moments alive throughout), to confirm it fits;
7. ``bf16``: one bf16-mixed step for the record.

A phase whose anonymous RSS passes ``--rss-limit`` stops itself (the machine may be shared). A
``results.json`` already in ``--out`` for the same settings is continued: finished phases are kept
(``--again`` redoes them), and a phase whose input was cleaned away gets it rewritten first.

    nice -n 15 python benchmarks/real_size.py --out /tmp/real-size           # VGGT-1B, about an hour
    python benchmarks/real_size.py --preset small --out /tmp/rs-small         # the same path, ~2 min
    python benchmarks/real_size.py --report /tmp/real-size/results.json       # the table again

Nothing is written into the repository; ``--out`` holds the checkpoints (tens of GB at real size)
and is emptied of them as the phases finish.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from real_size_meter import (
    RssGuard,
    Span,
    StepMeter,
    fingerprint,
    proc_status,
    same_fingerprint,
)

GIB = 2**30
SIZE = (154, 518)
SEQUENCE = "synth:urban?frames={frames}&seed=5&size={h}x{w}"


def network_config(preset: str) -> Any:
    """The whole network of a preset: ``vggt-1b`` or the planner's ``small`` / ``medium`` test networks."""
    from gpa_adapt.backbone import VGGTConfig
    from gpa_adapt.backbone.config import AggregatorConfig, CameraHeadConfig, DinoConfig, DPTHeadConfig

    if preset == "vggt-1b":
        return VGGTConfig.preset("vggt-1b")
    width, depth, dino_depth = {"small": (96, 4, 2), "medium": (384, 24, 2)}[preset]
    taps = (0, 1, 2, 3) if depth == 4 else (4, 11, 17, 23)
    dpt = DPTHeadConfig(
        dim_in=2 * width, features=32, out_channels=(16, 32, 64, 64), intermediate_layer_idx=taps
    )
    dino = DinoConfig(img_size=70, embed_dim=width, depth=dino_depth, num_heads=4)
    return VGGTConfig(
        img_size=70,
        embed_dim=width,
        aggregator=AggregatorConfig(img_size=70, embed_dim=width, depth=depth, num_heads=4, patch_embed=dino),
        camera_head=CameraHeadConfig(dim_in=2 * width, trunk_depth=1, num_heads=4),
        depth_head=dpt,
        point_head=DPTHeadConfig(
            dim_in=2 * width,
            features=32,
            out_channels=(16, 32, 64, 64),
            intermediate_layer_idx=taps,
            output_dim=4,
            activation="inv_log",
        ),
        track_head=None,
    )


def overrides(state: dict, window: int, steps: int, precision: str = "32-true") -> list[str]:
    """The recipe overrides of every fit here (and of the plan printed next to it)."""
    h, w = state["size"]
    spec = SEQUENCE.format(frames=max(16, 2 * window), h=h, w=w)
    return [
        f"backbone.source={state['checkpoint']}",
        f"data.train=[{spec}]",
        f"data.resize=[{h},{w}]",
        f"data.window={window}",
        "data.num_workers=0",
        f"loss.sampling.num_anchors={min(3, window)}",
        "eval.sequences=[]",
        f"eval.resize=[{h},{w}]",
        "eval.window=4",
        f"trainer.max_steps={steps}",
        f"trainer.precision={precision}",
        "trainer.accelerator=cpu",
        "trainer.devices=1",
        "trainer.log_every_n_steps=1",
        "trainer.enable_progress_bar=false",
        "trainer.enable_model_summary=false",
        "threads=1",
    ]


# --------------------------------------------------------------------------------------------------
# phases (each runs in its own process: python real_size.py --phase NAME --state STATE.json)


def phase_checkpoint(state: dict) -> dict:
    from gpa_adapt.backbone import build_vggt, save_backbone

    span = Span()
    with span.measure(profile=False):
        start = time.perf_counter()
        torch.manual_seed(0)
        model = build_vggt(network_config(state["preset"]))
        built = time.perf_counter()
        size = save_backbone(model, state["checkpoint"])
    params = sum(p.numel() for p in model.parameters())
    return {**span.record, "bytes": size, "parameters": params, "build_seconds": built - start}


def _fit(state: dict, name: str, window: int, steps: int, precision: str, *, stop_at=None, resume=False):
    from lightning.pytorch.callbacks import Callback

    from gpa_adapt.adapt import fit
    from gpa_adapt.errors import Interrupted
    from gpa_adapt.recipe import load_recipe

    recipe = load_recipe("kitti", overrides(state, window, steps, precision))
    meter = StepMeter()
    callbacks: list[Any] = [meter]
    if stop_at is not None:

        class SigtermAt(Callback):
            def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
                if trainer.global_step == stop_at:
                    os.kill(os.getpid(), signal.SIGTERM)

        callbacks.append(SigtermAt())
    run_dir = Path(state["out"]) / name
    span = Span()
    result: dict[str, Any] = {}
    with span.measure(profile=False):
        try:
            summary = fit(recipe, run_dir, resume=resume, callbacks=callbacks, say=lambda _: None)
            result["global_step"] = summary["global_step"]
            result["precision"] = summary.get("precision")
        except Interrupted as err:
            result["interrupted_at"] = err.step
    result.update(process=span.record, steps=meter.steps, run_dir=str(run_dir))
    numbered = sorted((run_dir / "checkpoints").glob("step*.ckpt"))
    result["numbered_ckpt_bytes"] = sum(path.stat().st_size for path in numbered)
    for path in numbered:  # older runs kept stepNNNNNN.ckpt beside last.ckpt (11.5 GB each here)
        path.unlink()
    last = run_dir / "checkpoints" / "last.ckpt"
    if last.is_file():
        result["ckpt_bytes"] = last.stat().st_size
        if meter.steps:
            result["ckpt_save_seconds"] = last.stat().st_mtime - meter.steps[-1]["end_time"]
    adapted = run_dir / "adapted.safetensors"
    if meter.start_fingerprints and adapted.is_file():
        result["changes"] = _changes(adapted, meter)
    return result


def _changes(adapted: Path, meter: StepMeter) -> dict:
    """Which parameters the run changed, read tensor by tensor from the exported file."""
    from safetensors import safe_open

    trainable = set(meter.trainable)
    changed, unchanged_trainable, changed_frozen = 0, [], []
    with safe_open(str(adapted), framework="pt") as handle:
        for name, start in meter.start_fingerprints.items():
            moved = not same_fingerprint(start, fingerprint(handle.get_tensor(name)))
            if name in trainable:
                changed += moved
                if not moved:
                    unchanged_trainable.append(name)
            elif moved:
                changed_frozen.append(name)
    return {
        "trainable": len(trainable),
        "frozen": len(meter.start_fingerprints) - len(trainable),
        "trainable_changed": changed,
        "trainable_unchanged": unchanged_trainable,
        "frozen_changed": changed_frozen,
    }


def phase_fit(state: dict) -> dict:
    return _fit(state, "straight", state["window"], 2, "32-true")


def phase_stop(state: dict) -> dict:
    return _fit(state, "resumed", state["window"], 2, "32-true", stop_at=1)


def phase_resume(state: dict) -> dict:
    result = _fit(state, "resumed", state["window"], 2, "32-true", resume=True)
    result["equal_to_straight"] = _equal_files(
        Path(state["out"]) / "straight" / "adapted.safetensors",
        Path(result["run_dir"]) / "adapted.safetensors",
    )
    return result


def _equal_files(a: Path, b: Path) -> dict:
    from safetensors import safe_open

    with safe_open(str(a), framework="pt") as fa, safe_open(str(b), framework="pt") as fb:
        keys = sorted(fa.keys())
        same = sorted(fb.keys()) == keys
        differing = [k for k in keys if same and not torch.equal(fa.get_tensor(k), fb.get_tensor(k))]
    return {
        "tensors": len(keys),
        "same_keys": same,
        "differing": differing[:10],
        "equal": same and not differing,
    }


def phase_export(state: dict) -> dict:
    from gpa_adapt.cli import main

    source = Path(state["out"]) / "straight" / "checkpoints" / "last.ckpt"
    target = Path(state["out"]) / "export.safetensors"
    span = Span()
    with span.measure(profile=False):
        code = main(["export", "--checkpoint", str(source), "--out", str(target), "--overwrite"])
    record = {
        **span.record,
        "exit": code,
        "bytes": target.stat().st_size,
        "ckpt_bytes": source.stat().st_size,
    }
    record["equal_to_fit_export"] = _equal_files(
        Path(state["out"]) / "straight" / "adapted.safetensors", target
    )
    record["layout"] = _official_layout(Path(state["checkpoint"]), target)
    return record


def _official_layout(official: Path, exported: Path) -> dict:
    """The exported keys are the official file's (same names and shapes); it loads back as VGGT."""
    from safetensors import safe_open

    from gpa_adapt.backbone import load_backbone

    with safe_open(str(official), framework="pt") as fo, safe_open(str(exported), framework="pt") as fe:
        shapes = {k: fo.get_slice(k).get_shape() for k in fo.keys()}  # noqa: SIM118 (safe_open is not iterable)
        mine = {k: fe.get_slice(k).get_shape() for k in fe.keys()}  # noqa: SIM118
    model = load_backbone(exported, heads=("camera", "depth"))
    loaded = len(model.state_dict())
    del model
    return {
        "keys": len(mine),
        "keys_outside_official": sorted(set(mine) - set(shapes))[:5],
        "shape_mismatches": [k for k in mine if k in shapes and list(shapes[k]) != list(mine[k])][:5],
        "official_keys_not_exported": sorted({k.split(".")[0] for k in set(shapes) - set(mine)}),
        "loaded_tensors": loaded,
    }


def phase_predict(state: dict) -> dict:
    from gpa_adapt.backbone.aggregator import Aggregator
    from gpa_adapt.cli import main

    h, w = state["size"]
    kept: list[int] = []
    handle = torch.nn.modules.module.register_module_forward_hook(
        lambda module, args, out: (
            kept.append(sum(t is not None for t in out[0])) if isinstance(module, Aggregator) else None
        )
    )
    out = Path(state["out"]) / "pred"
    argv = ["predict", "--checkpoint", str(Path(state["out"]) / "export.safetensors")]
    argv += ["--sequence", SEQUENCE.format(frames=12, h=h, w=w), "--out", str(out), "--window", "4"]
    argv += ["--overwrite", "trainer.precision=32-true"]  # the plan below is for fp32
    span = Span()
    with span.measure():
        code = main(argv)
    handle.remove()
    weights = 4 * state["parameters_camera_depth"]
    return {**span.record, "exit": code, "kept_layers_per_window": kept, "weights_bytes": weights}


def phase_bf16(state: dict) -> dict:
    return _fit(state, "bf16", state["window"], 1, "bf16-mixed")


def phase_budget(state: dict) -> dict:
    # two steps: the first has no optimizer state through its forward and backward yet
    return _fit(state, "budget", state["budget_window"], 2, "32-true")


PHASES = {
    "checkpoint": phase_checkpoint,
    "fit": phase_fit,
    "stop": phase_stop,
    "resume": phase_resume,
    "export": phase_export,
    "predict": phase_predict,
    "budget": phase_budget,
    "bf16": phase_bf16,
}
NEEDS = {
    "vggt.safetensors": ("checkpoint", {"fit", "stop", "resume", "export", "budget", "bf16"}),
    "straight": ("fit", {"resume", "export"}),
    "resumed": ("stop", {"resume"}),
    "export.safetensors": ("export", {"predict"}),
    "budget": ("budget", set()),
    "bf16": ("bf16", set()),
}
"""What each phase leaves in ``--out`` (tens of GB at real size): the phase that writes it and the
later phases that read it; it is deleted once none of those is still to run."""


# --------------------------------------------------------------------------------------------------
# the parent: phases in order, plans, the table


def plans(state: dict) -> dict:
    """The plans of what was run, for exactly its overrides (training) and shape (inference)."""
    from gpa_adapt.plan import plan_inference_memory
    from gpa_adapt.plan_fit import largest_window, plan_recipe, recipe_network_config
    from gpa_adapt.recipe import load_recipe

    config = network_config(state["preset"])

    def kitti(window: int, steps: int, precision: str = "32-true"):
        return load_recipe("kitti", overrides(state, window, steps, precision))

    def plan(window: int, steps: int, precision: str = "32-true") -> dict:
        result = plan_recipe(kitti(window, steps, precision), config=config)
        return {"peak": result.peak, "activations": result.activations, "text": result.format()}

    network = recipe_network_config(kitti(state["window"], 2), config=config)
    predict = plan_inference_memory(network, 4, tuple(state["size"]), "fp32")
    out = {
        "fit": plan(state["window"], 2),
        "bf16": plan(state["window"], 1, "bf16-mixed"),
        "predict": {"peak": predict.peak, "kept": list(predict.kept_layers), "text": predict.format()},
    }
    if state.get("budget"):
        window = largest_window(kitti(state["window"], 2), state["budget"], config=config)
        out["budget"] = {"window": window, **(plan(window, 2) if window else {})}
    return out


MALLOC = {"MALLOC_MMAP_THRESHOLD_": "65536"}
"""glibc gives every allocation above 64 KiB its own mapping, returned to the system when freed. Its
default raises that threshold to the largest block freed so far (up to 32 MiB, the size of most of
VGGT-1B's weights), after which freed activations, gradients and loaded weights stay in the heap:
a medium network's step measured 1.7 GiB more anonymous RSS than its tensors that way against 0.3
GiB with this setting, which makes RSS comparable with the tensor peak the plan predicts."""


def run_phase(name: str, state_path: Path, rss_limit: int) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1", **MALLOC)
    start = time.perf_counter()
    command = [sys.executable, __file__, "--phase", name, "--state", str(state_path)]
    result = subprocess.run([*command, "--rss-limit", str(rss_limit)], env=env, text=True)
    if result.returncode != 0:
        raise SystemExit(f"phase {name} failed with exit status {result.returncode}")
    record = json.loads((state_path.parent / f"phase-{name}.json").read_text())
    record["wall_seconds"] = time.perf_counter() - start
    print(f"[{time.strftime('%H:%M:%S')}] phase {name} done in {record['wall_seconds']:.0f} s", flush=True)
    return record


def main(argv: list[str] | None = None) -> int:
    from gpa_adapt.plan_inference import parse_memory

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="vggt-1b", choices=["vggt-1b", "medium", "small"])
    parser.add_argument("--out", default="/tmp/gpa-adapt-real-size", help="work folder (checkpoints)")
    parser.add_argument("--window", type=int, default=2, help="training window of fit/resume/bf16")
    parser.add_argument("--size", default="154x518", help="HEIGHTxWIDTH of training and prediction")
    parser.add_argument(
        "--budget",
        default="15GiB",
        help="plan --memory budget whose longest window is trained for a step ('' skips)",
    )
    parser.add_argument("--skip", default="", help="comma-separated phases to leave out (e.g. bf16,budget)")
    parser.add_argument(
        "--rss-limit",
        type=parse_memory,
        default=parse_memory("17.5GB"),
        help="a phase whose anonymous RSS passes this stops itself (the machine is shared)",
    )
    parser.add_argument(
        "--again", action="store_true", help="redo phases a results.json in --out already has"
    )
    parser.add_argument("--phase", help=argparse.SUPPRESS)
    parser.add_argument("--state", help=argparse.SUPPRESS)
    parser.add_argument("--report", help="print the table of a results.json again (plans recomputed)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.phase:
        RssGuard(args.rss_limit).start()
        state = json.loads(Path(args.state).read_text())
        record = PHASES[args.phase](state)
        record["rss_end"] = proc_status("VmRSS")
        (Path(args.state).parent / f"phase-{args.phase}.json").write_text(json.dumps(record, default=str))
        return 0
    if args.report:
        results = json.loads(Path(args.report).read_text())
        results["plans"] = plans(results["state"])
        print(format_table(results))
        return 0
    return rehearse(args)


def rehearse(args: argparse.Namespace) -> int:
    from gpa_adapt.backbone import VGGTConfig
    from gpa_adapt.plan import _parameters
    from gpa_adapt.plan_inference import parse_memory

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    h, w = (int(v) for v in args.size.split("x"))
    config = network_config(args.preset)
    camera_depth = VGGTConfig.from_dict(config.to_dict()).with_heads(("camera", "depth"))
    state = {
        "preset": args.preset,
        "out": str(out),
        "checkpoint": str(out / "vggt.safetensors"),
        "window": args.window,
        "size": [h, w],
        "budget": parse_memory(args.budget) if args.budget else None,
        "parameters_camera_depth": sum(c for c, _ in _parameters(camera_depth).values()),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "host": {"cpus": os.cpu_count(), "torch": torch.__version__, "threads": 1, "env": MALLOC},
    }
    skip = {s for s in args.skip.split(",") if s}
    results: dict[str, Any] = {"state": state, "phases": {}}
    the_plans = plans(state)
    if "budget" in the_plans:
        state["budget_window"] = the_plans["budget"]["window"]
    if not state.get("budget_window"):
        skip.add("budget")
    previous = out / "results.json"
    if previous.is_file() and not args.again:
        earlier = json.loads(previous.read_text())
        if all(earlier["state"].get(k) == state.get(k) for k in SAME_RUN):
            results["phases"] = earlier["phases"]
            if earlier["state"].get("budget_window") != state.get("budget_window"):
                results["phases"].pop("budget", None)  # the plan now picks another window
    state_path = out / "state.json"
    state_path.write_text(json.dumps(state))
    pending = _pending(out, [n for n in PHASES if n not in skip and n not in results["phases"]])
    print(f"phases to run: {', '.join(pending) or 'none'}", flush=True)
    while pending:
        name = pending.pop(0)
        results["phases"][name] = run_phase(name, state_path, args.rss_limit)
        results["plans"] = the_plans
        previous.write_text(json.dumps(results, default=str, indent=1))
        _clean(out, pending)
    results["plans"] = the_plans
    previous.write_text(json.dumps(results, default=str, indent=1))
    print(format_table(results))
    return 0


SAME_RUN = ("preset", "window", "size")
"""State fields that must match for a ``results.json`` in ``--out`` to be continued rather than redone."""


def _pending(out: Path, wanted: list[str]) -> list[str]:
    """``wanted`` in phase order, with the phases that rewrite what a wanted phase reads and is gone."""
    pending = set(wanted)
    grown = True
    while grown:
        grown = False
        for artifact, (producer, readers) in NEEDS.items():
            if producer not in pending and readers & pending and not (out / artifact).exists():
                pending.add(producer)
                grown = True
    return [n for n in PHASES if n in pending]


def _clean(out: Path, pending: list[str]) -> None:
    """Drop what no phase still to run reads (checkpoints: tens of GB at real size)."""
    for artifact, (_, readers) in NEEDS.items():
        path = out / artifact
        if readers & set(pending):
            continue
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def _gib(value: Any) -> str:
    return f"{value / GIB:.2f}" if isinstance(value, int | float) else "-"


def _ratio(measured: Any, planned: Any) -> str:
    return f"{planned / measured:.3f}" if measured and planned else "-"


def format_table(results: dict) -> str:
    state, phases, plan = results["state"], results["phases"], results["plans"]
    lines = [
        f"real-size rehearsal: {state['preset']} at {state['size'][0]}x{state['size'][1]}, training window "
        f"{state['window']}, {state['host']['cpus']} CPUs, 1 thread, torch {state['host']['torch']}",
        f"command: {state['command']}",
        "",
        f"{'what':<34}{'seconds':>9}{'fwd GiB':>9}{'plan fwd':>9}{'tensor GiB':>12}{'plan GiB':>10}"
        f"{'plan/meas':>10}{'RSS GiB':>9}{'anon GiB':>10}",
    ]

    def row(label: str, record: dict, planned: Any = None, activations: Any = None) -> None:
        # plan fwd: what the step held at the end of its forward (parameters, and from step 2 on the
        # optimizer state) plus the planned activations
        forward = record["tracked_start"] + activations if activations is not None else None
        lines.append(
            f"{label:<34}{record.get('seconds', 0):>9.1f}{_gib(record.get('tensor_peak_forward')):>9}"
            f"{_gib(forward):>9}"
            f"{_gib(record.get('tensor_peak')):>12}"
            f"{_gib(planned):>10}{_ratio(record.get('tensor_peak'), planned):>10}"
            f"{_gib(record.get('rss_peak')):>9}{_gib(record.get('anon_peak')):>10}"
        )

    if "checkpoint" in phases:
        row("write random checkpoint", phases["checkpoint"])
    for name, label, key in (
        ("fit", "fit step", "fit"),
        ("stop", "stopped run, step", "fit"),
        ("resume", "resumed run, step", "fit"),
        ("bf16", "bf16-mixed step", "bf16"),
        ("budget", "budget window, step", "budget"),
    ):
        if name not in phases:
            continue
        for step in phases[name]["steps"]:
            planned = plan.get(key, {})
            row(
                f"{label} {step['step']} (loss {step['loss']:.4f})",
                step,
                planned.get("peak"),
                planned.get("activations"),
            )
        row(f"{label.split(',')[0]}: whole process", phases[name]["process"])
    if "export" in phases:
        row("export (whole process)", phases["export"])
    if "predict" in phases:
        row("predict 12 frames, window 4", phases["predict"], plan["predict"]["peak"])
    lines.append("")
    lines += _checks(state, phases, plan)
    return "\n".join(lines)


def _checks(state: dict, phases: dict, plan: dict) -> list[str]:
    lines = []
    if "fit" in phases:
        changes = phases["fit"].get("changes", {})
        losses = [s["loss"] for s in phases["fit"]["steps"]]
        lines.append(
            f"fit: losses {', '.join(f'{v:.5f}' for v in losses)} (finite: "
            f"{all(torch.isfinite(torch.tensor(losses)).tolist())}); trained tensors changed "
            f"{changes.get('trainable_changed')}/{changes.get('trainable')} (unchanged: "
            f"{changes.get('trainable_unchanged')}); frozen tensors changed "
            f"{len(changes.get('frozen_changed', []))}/{changes.get('frozen')}; checkpoint "
            f"{_gib(phases['fit'].get('ckpt_bytes'))} GiB"
        )
    if "resume" in phases:
        eq = phases["resume"]["equal_to_straight"]
        lines.append(
            f"resume: stopped by SIGTERM at step {phases.get('stop', {}).get('interrupted_at')}, resumed to "
            f"step {phases['resume'].get('global_step')}; {eq['tensors']} tensors, equal to the "
            f"uninterrupted run: {eq['equal']} (differing: {eq['differing']})"
        )
    if "export" in phases:
        ex = phases["export"]
        lay = ex["layout"]
        weights = 4 * state["parameters_camera_depth"]
        lines.append(
            f"export: {_gib(ex['bytes'])} GiB file from a {_gib(ex['ckpt_bytes'])} GiB training checkpoint; "
            f"peak RSS {_gib(ex['rss_peak'])} GiB, anonymous {_gib(ex['anon_peak'])} GiB over a start of "
            f"{_gib(ex['rss_start'])} GiB (weights {_gib(weights)} GiB); equal to fit's export: "
            f"{ex['equal_to_fit_export']['equal']}; official layout: {lay['keys']} keys, "
            f"{len(lay['keys_outside_official'])} outside it, {len(lay['shape_mismatches'])} shape "
            f"mismatches, heads not exported: {lay['official_keys_not_exported']}; load_backbone read "
            f"{lay['loaded_tensors']}"
        )
    if "predict" in phases:
        kept = phases["predict"]["kept_layers_per_window"]
        lines.append(
            f"predict: aggregator layer outputs kept in each of the {len(kept)} windows: {kept} (the plan "
            f"keeps layers {', '.join(map(str, plan['predict']['kept']))})"
        )
    if "budget" in plan:
        window = plan["budget"]["window"]
        planned = _gib(plan["budget"].get("peak"))
        fits = f"window {window} fits (planned {planned} GiB)" if window else "no window fits"
        run = phases.get("budget", {}).get("steps", [])
        measured = f"; measured {_gib(max(s['tensor_peak'] for s in run))} GiB" if run else "; not run"
        lines.append(f"plan --memory {_gib(state['budget'])} GiB --device cpu at this size: {fits}{measured}")
    return lines


if __name__ == "__main__":
    sys.exit(main())
