"""Fidelity benchmark of the adaptation: a suite of targets, the baselines, Table II and Table IV.

Every target (each synthetic preset on turning routes, plus the real KITTI 06 clip when
``../shared/data`` is present) is adapted from the packaged checkpoint with several training seeds,
using the benchmark recipe (``--recipe``, default ``bench``: the packaged recipe the demo also
inherits from) and scored with the one evaluation path of ``gpa-adapt fit``. Per target it prints,
all Sim(3)-aligned ATE RMSE in metres: constant velocity, OpenCV VO, the unadapted network read with
VGGT's heads and with the GPA heads, and the adapted network (mean ± std over seeds), then the depth
AbsRel of the same readings (median-scaled). Then the Table II rows (``backbone.init`` full / heads /
attention / dino) and the ten Table IV ablations on the same suite, ranked by their mean ATE next to
the paper's ranking (its KITTI 09 column).

    python benchmarks/adaptation.py                  # the whole benchmark (about an hour on 2 cores)
    python benchmarks/adaptation.py --quick          # 2 targets, 1 seed, no Table II / IV (minutes)
    python benchmarks/adaptation.py --only suite     # skip Table II / IV
    python benchmarks/adaptation.py --only suite --seeds 2 --first-seed 1 --json b.json  # later seeds
    python benchmarks/adaptation.py --report a.json b.json   # merged tables

Runs go to worker processes (``--workers``, default 2) with one torch thread each, so a result
depends only on its seed; ``--threads 2 --workers 1`` measures the 2-thread numbers. The JSON of all
runs goes to ``--json`` (default ``benchmarks/results/adaptation.json``).
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import re
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
KITTI_CLIP = ROOT.parent / "shared" / "data" / "kitti-06-clip"
PRESETS = ("clear", "urban", "snow", "dusk")
ROUTES = ("curves", "junctions")
TARGET_SEED = 5000  # rendering seeds of the targets: never used by the pre-training script
TABLE_II = ("full", "heads", "attention", "dino")
# Paper Table IV, KITTI 09 ATE (m): the ranking the ablations are compared with (higher = more harmful).
PAPER_TABLE_IV = {
    "no_geometric_weighting": 62.777,
    "two_nearest_sources": 43.372,
    "forward_only": 42.306,
    "adjacent_pairs_only": 41.815,
    "no_automask": 40.150,
    "no_depth_consistency": 33.881,
    "l1_only": 30.312,
    "softmin_aggregation": 28.291,
    "mean_aggregation": 24.798,
    "no_smoothness": 23.213,
}
PAPER_FULL = 19.694


def targets(frames: int, size: str, quick: bool) -> dict[str, str]:
    """``{label: sequence spec}`` of the suite."""
    found = {}
    for k, preset in enumerate(PRESETS):
        for j, route in enumerate(ROUTES):
            seed = TARGET_SEED + 10 * k + j
            found[f"{preset}/{route}"] = (
                f"synth:{preset}?route={route}&frames={frames}&seed={seed}&size={size}"
            )
    if KITTI_CLIP.is_dir():
        found["kitti-06-clip"] = f"kitti:{KITTI_CLIP}"
    if quick:
        found = dict(list(found.items())[:: max(1, len(found) // 2)][:2])
    return found


def ablation_overrides(name: str) -> list[str]:
    """The keys an ablation recipe changes relative to the recipe it inherits from, as overrides."""
    from omegaconf import OmegaConf

    from gpa_adapt.recipe import load_recipe, recipe_path, recipe_to_dict

    path = recipe_path(f"ablations/{name}")
    parent = OmegaConf.to_container(OmegaConf.load(path)).get("defaults", ["base"])
    base = recipe_to_dict(
        load_recipe(parent[0] if isinstance(parent, list) else parent, check_components=False)
    )
    ablated = recipe_to_dict(load_recipe(path, check_components=False))

    def diff(a: Any, b: Any, prefix: str) -> list[str]:
        if isinstance(a, dict) and isinstance(b, dict):
            return [item for key in b for item in diff(a.get(key), b[key], f"{prefix}{key}.")]
        return [] if a == b else [f"{prefix[:-1]}={json.dumps(b)}"]

    return [o for o in diff(base, ablated, "") if o.startswith("loss.")]


def training_spec(spec: str, overrides: list[str]) -> str:
    """The spec a target is adapted on: with ``data.loss_scale=S`` a synthetic target is rendered at S
    times its size (a camera of S times the resolution; the network still sees the evaluated size)."""
    scales = [o.split("=", 1)[1] for o in overrides if o.startswith("data.loss_scale=")]
    if not scales or not spec.startswith("synth:"):
        return spec
    scale = int(scales[-1])

    def scaled(match: re.Match[str]) -> str:
        return f"size={int(match.group(1)) * scale}x{int(match.group(2)) * scale}"

    return re.sub(r"size=(\d+)x(\d+)", scaled, spec)


def run_one(job: dict[str, Any]) -> dict[str, Any]:
    """One adaptation (worker process): returns the job with its summary metrics."""
    import torch

    torch.set_num_threads(job["threads"])
    from gpa_adapt.adapt import fit
    from gpa_adapt.recipe import load_recipe

    overrides = [
        f"data.train=[{training_spec(job['spec'], job['overrides'])}]",
        f"eval.sequences=[{job['spec']}]",
        f"seed={job['seed']}",
        f"threads={job['threads']}",
        "trainer.enable_progress_bar=false",
        f"eval.before={'true' if job['score_before'] else 'false'}",
        f"eval.baselines={json.dumps(job['baselines'])}",
        "eval.plot=false",
        *job["overrides"],
    ]
    recipe = load_recipe(job["recipe"], overrides)
    start = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        summary = fit(recipe, Path(tmp) / "run", say=lambda _line: None)
    out = {**job, "seconds": time.time() - start}
    for tag in ("before", "before_gpa", "after"):
        if tag in summary:
            out[tag] = summary[tag]["ate_rmse"]
            if "depth" in summary[tag]:
                out[f"{tag}_abs_rel"] = summary[tag]["depth"]["abs_rel"]
    for name, result in summary.get("baselines", {}).items():
        out[name] = result["ate_rmse"]
    return out


def _fmt(values: list[float]) -> str:
    values = [v for v in values if v is not None and math.isfinite(v)]
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{statistics.mean(values):.3f} ± {statistics.stdev(values):.3f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", default="bench", help="recipe adapted on every target (default bench)")
    parser.add_argument("--seeds", type=int, default=3, help="training seeds per target (default 3)")
    parser.add_argument(
        "--first-seed",
        type=int,
        default=0,
        help="first training seed (default 0; the baselines and the unadapted network are scored "
        "with seed 0 only, so later seeds can run in another sitting and merge with --report)",
    )
    parser.add_argument("--frames", type=int, default=60, help="frames per synthetic target (default 60)")
    parser.add_argument("--size", default="56x168", help="HxW of the synthetic targets (default 56x168)")
    parser.add_argument("--workers", type=int, default=2, help="parallel runs (default 2)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run (default 1)")
    parser.add_argument(
        "--only",
        choices=("suite", "tables", "table2", "table4"),
        help="only the suite, Table II and IV, Table II or Table IV",
    )
    parser.add_argument("--quick", action="store_true", help="2 targets, 1 seed, no tables")
    parser.add_argument(
        "--targets", nargs="+", metavar="GLOB", help="only the targets matching these globs (e.g. 'snow/*')"
    )
    parser.add_argument("overrides", nargs="*", help="recipe overrides applied to every run (key=value)")
    parser.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "adaptation.json")
    parser.add_argument(
        "--report", type=Path, nargs="+", metavar="JSON", help="print the tables of saved runs (merged)"
    )
    args = parser.parse_args(argv)
    if args.report:
        saved = [run for path in args.report for run in json.loads(path.read_text())["runs"]]
        for run in saved:  # runs saved before the job flag was renamed carried it as "before"
            if isinstance(run.get("before"), bool):
                run["score_before"] = run.pop("before")
        report(saved, {r["target"]: r["spec"] for r in saved})
        return 0
    suite = targets(args.frames, args.size, args.quick)
    if args.targets:
        suite = {k: v for k, v in suite.items() if any(fnmatch.fnmatch(k, g) for g in args.targets)}
    seeds = 1 if args.quick else args.seeds
    base = {"recipe": args.recipe, "threads": args.threads, "overrides": list(args.overrides)}
    jobs: list[dict[str, Any]] = []
    if args.only in (None, "suite"):
        for label, spec in suite.items():
            for seed in range(args.first_seed, args.first_seed + seeds):
                first = seed == 0
                jobs.append(
                    {
                        **base,
                        "kind": "suite",
                        "target": label,
                        "spec": spec,
                        "seed": seed,
                        "score_before": first,
                        "baselines": ["constant_velocity", "opencv_vo"] if first else [],
                    }
                )
    if args.only != "suite" and not args.quick:
        for init in TABLE_II if args.only != "table4" else ():
            for label, spec in suite.items():
                jobs.append(
                    {
                        **base,
                        "kind": "table2",
                        "row": init,
                        "target": label,
                        "spec": spec,
                        "seed": 0,
                        "score_before": False,
                        "baselines": [],
                        "overrides": [*args.overrides, f"backbone.init={init}"],
                    }
                )
        for name in PAPER_TABLE_IV if args.only != "table2" else ():
            extra = ablation_overrides(name)
            for label, spec in suite.items():
                jobs.append(
                    {
                        **base,
                        "kind": "table4",
                        "row": name,
                        "target": label,
                        "spec": spec,
                        "seed": 0,
                        "score_before": False,
                        "baselines": [],
                        "overrides": [*args.overrides, *extra],
                    }
                )
    start = time.time()
    print(
        f"{len(jobs)} runs on {args.workers} worker(s) x {args.threads} thread(s); recipe {args.recipe}",
        flush=True,
    )
    results = []
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        for i, result in enumerate(pool.map(run_one, jobs), 1):
            results.append(result)
            print(
                f"  [{i}/{len(jobs)}] {result['kind']} {result.get('row', '')} {result['target']} "
                f"seed {result['seed']}: after {result.get('after', float('nan')):.3f} m "
                f"({result['seconds']:.0f} s)",
                flush=True,
            )
    report(results, suite)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(
        json.dumps({"args": vars(args) | {"json": str(args.json)}, "runs": results}, indent=1)
    )
    print(f"\nwall time {time.time() - start:.0f} s; runs written to {args.json}")
    return 0


def report(results: list[dict[str, Any]], suite: dict[str, str]) -> None:
    """Print the per-target table, Table II and the Table IV ranking."""
    suite_runs = [r for r in results if r["kind"] == "suite"]
    if suite_runs:
        print("\nATE RMSE (m), Sim(3)-aligned; after = mean ± std over training seeds")
        columns = ("constant_velocity", "opencv_vo", "before", "before_gpa", "after")
        print(f"{'target':<22}" + "".join(f"{c:>18}" for c in columns) + f"{'after < all?':>14}")
        wins = 0
        counts = {"before": 0, "before_gpa": 0, "both": 0, "constant_velocity": 0, "opencv_vo": 0}
        means: dict[str, list[float]] = {c: [] for c in columns}
        for label, cells in target_cells(suite_runs, suite, columns):
            mean = {c: statistics.mean(v) if v else math.nan for c, v in cells.items()}
            beats = all(mean["after"] < mean[c] for c in ("constant_velocity", "before", "before_gpa"))
            wins += beats
            for c in ("before", "before_gpa", "constant_velocity", "opencv_vo"):
                counts[c] += mean["after"] < mean[c]
            counts["both"] += mean["after"] < min(mean["before"], mean["before_gpa"])
            for c in columns:
                means[c].append(mean[c])
            print(
                f"{label:<22}"
                + "".join(f"{_fmt(cells[c]):>18}" for c in columns)
                + f"{'yes' if beats else 'NO':>14}"
            )
        print(f"{'mean':<22}" + "".join(f"{statistics.mean(means[c]):>18.3f}" for c in columns))
        n = len(means["after"])
        print(
            f"adapted (mean over seeds) < before on {counts['before']} of {n} targets, "
            f"< before_gpa on {counts['before_gpa']}, < both on {counts['both']}, "
            f"< constant velocity on {counts['constant_velocity']}, < OpenCV VO on {counts['opencv_vo']}"
        )
        print(f"adapted beats constant velocity and both unadapted readings on {wins} of {n} targets")
        depth_report(suite_runs, suite)
    for kind, title in (("table2", "Table II (backbone.init)"), ("table4", "Table IV ablations")):
        runs = [r for r in results if r["kind"] == kind]
        if not runs:
            continue
        rows = sorted(
            {r["row"] for r in runs},
            key=lambda row: -statistics.mean([r["after"] for r in runs if r["row"] == row]),
        )
        print(f"\n{title}: mean ATE over the suite (m), worst first")
        for row in rows:
            values = [r["after"] for r in runs if r["row"] == row]
            paper = PAPER_TABLE_IV.get(row)
            note = f"   paper KITTI 09: {paper:.1f} (full {PAPER_FULL:.1f})" if paper else ""
            print(f"  {row:<26}{statistics.mean(values):>10.3f}{note}")
        if kind == "table4":
            ours = rows
            paper_rank = sorted(PAPER_TABLE_IV, key=lambda n: -PAPER_TABLE_IV[n])
            common = [n for n in paper_rank if n in ours]
            rho = _spearman([ours.index(n) for n in common], [paper_rank.index(n) for n in common])
            print(f"  rank correlation with the paper (Spearman): {rho:.2f}")


def target_cells(
    suite_runs: list[dict[str, Any]], suite: dict[str, str], columns: tuple[str, ...]
) -> list[tuple[str, dict[str, list[float]]]]:
    """``[(target, {column: values over its runs})]`` in suite order, targets without runs left out."""
    found = []
    for label in suite:
        runs = [r for r in suite_runs if r["target"] == label]
        if runs:
            found.append((label, {c: [r[c] for r in runs if c in r] for c in columns}))
    return found


def depth_report(suite_runs: list[dict[str, Any]], suite: dict[str, str]) -> None:
    """Print the suite's depth AbsRel (median-scaled, against the targets' true depth) before and
    after adaptation, so that a recipe is not chosen on the trajectory alone (runs saved before
    depth was recorded show ``-``)."""
    columns = ("before_abs_rel", "before_gpa_abs_rel", "after_abs_rel")
    if not any(c in r for r in suite_runs for c in columns):
        return
    print("\ndepth AbsRel, median-scaled; after = mean ± std over training seeds")
    print(f"{'target':<22}" + "".join(f"{c:>22}" for c in columns))
    better, n = 0, 0
    means: dict[str, list[float]] = {c: [] for c in columns}
    for label, cells in target_cells(suite_runs, suite, columns):
        print(f"{label:<22}" + "".join(f"{_fmt(cells[c]):>22}" for c in columns))
        if all(cells.values()):
            n += 1
            better += statistics.mean(cells["after_abs_rel"]) < statistics.mean(cells["before_abs_rel"])
            for c in columns:
                means[c].append(statistics.mean(cells[c]))
    if n:
        row = "".join(f"{statistics.mean(means[c]):>22.3f}" for c in columns)
        print(f"{f'mean ({n} targets)':<22}{row}")
    print(f"adapted depth (mean over seeds) < before on {better} of {n} targets")


def _spearman(a: list[int], b: list[int]) -> float:
    n = len(a)
    if n < 2:
        return math.nan
    return 1 - 6 * sum((x - y) ** 2 for x, y in zip(a, b)) / (n * (n * n - 1))


if __name__ == "__main__":
    sys.exit(main())
