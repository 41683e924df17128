"""Run every CPU benchmark with ``--quick`` in one process and print one table of the ratios.

Each script under ``benchmarks/`` is imported from its path (``importlib``) and its
``main(["--quick"])`` is called -- in a fresh child process per benchmark, because several of them
measure the peak RSS (``ru_maxrss``) of their own subprocesses, and Linux children inherit that
peak from a large parent. The rows it returns are reduced to the ratios it measured against its own
in-process baseline. A benchmark that fails, times out or is missing shows its error in the table
instead of stopping the run. About 5-10 minutes on a 2-core CPU.

    python benchmarks/run_all.py
    python benchmarks/run_all.py --only merging,checkpointing
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

# (script, what its ratio means)
BENCHMARKS = [
    ("backbone", "backbone forward FLOP/s / fp32 matmul FLOP/s"),
    ("loss", "GPA loss: batched over pairs vs per-pair loop (speed-up)"),
    ("data", "data loader windows/s vs 0 workers"),
    ("inference", "chained inference peak RSS, long / short sequence (flat = 1)"),
    ("inference_memory", "no-grad peak of the lean path / every layer kept (lower is better)"),
    ("load_memory", "checkpoint loading peak RSS / file size"),
    ("synth", "synthetic renderer"),
    ("checkpointing", "activation checkpointing: memory x / time x vs off"),
    ("merging", "token merging speed-up (aggregator forward) vs unmerged"),
    ("posegraph", "pose graph with loops: time / chaining time on the same windows"),
]
_LABEL_KEYS = ("case", "mode", "name", "config", "source", "variant")
_RATIO_HINTS = ("ratio", "speedup", "speed_up", "over", "saved", "added", "per_s")


def load_script(name: str):
    """Import ``benchmarks/<name>.py`` as a module (they are scripts, not a package)."""
    path = HERE / f"{name}.py"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    spec = importlib.util.spec_from_file_location(f"benchmark_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _label(row: dict) -> str:
    parts = [str(row[k]) for k in _LABEL_KEYS if k in row]
    parts += [f"{k}={row[k]}" for k in ("workers", "frames") if k in row and k not in _LABEL_KEYS]
    return " ".join(dict.fromkeys(parts)) or "-"


def _format(value: object) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.3g}"
    return str(value)


def summarise(rows: list[dict]) -> list[tuple[str, str]]:
    """``(label, "key=value ...")`` for every row that measured a ratio-like number."""
    lines = []
    for row in rows:
        if "error" in row:
            lines.append((_label(row), f"error: {row['error']}"))
            continue
        picked = [
            f"{k}={_format(v)}"
            for k, v in row.items()
            if isinstance(v, int | float)
            and not isinstance(v, bool)
            and any(h in k for h in _RATIO_HINTS)
            and not (isinstance(v, float) and math.isnan(v))
        ]
        if picked:
            lines.append((_label(row), " ".join(picked)))
    return lines


def _child(name: str, argv: list[str], rows_path: str) -> None:
    rows = load_script(name).main(argv)
    Path(rows_path).write_text(json.dumps(rows or [], default=str))


def run_one(name: str, argv: list[str], timeout: float = 600) -> tuple[list[tuple[str, str]], float, str]:
    """Run one benchmark in a child process; returns summary lines, seconds and its output."""
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as folder:
        rows_path = str(Path(folder) / "rows.json")
        command = [sys.executable, __file__, "--child", name, rows_path, json.dumps(argv)]
        try:
            result = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
            output = result.stdout + result.stderr
            if result.returncode == 0:
                rows = json.loads(Path(rows_path).read_text())
                lines = summarise(rows) or [("-", "returned no ratio")]
            else:
                last = [line for line in result.stderr.strip().splitlines() if line.strip()]
                lines = [("FAILED", last[-1] if last else f"exit status {result.returncode}")]
        except subprocess.TimeoutExpired:
            output, lines = "", [("FAILED", f"timed out after {timeout:.0f} s")]
    return lines, time.perf_counter() - start, output


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default="", help="comma-separated benchmark names")
    parser.add_argument("--full", action="store_true", help="run without --quick (long)")
    parser.add_argument("--verbose", action="store_true", help="also print each benchmark's own table")
    parser.add_argument("--timeout", type=float, default=600, help="seconds per benchmark")
    parser.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        name, rows_path, child_argv = args.child
        _child(name, json.loads(child_argv), rows_path)
        return []
    wanted = [n for n in args.only.split(",") if n] or [n for n, _ in BENCHMARKS]
    meaning = dict(BENCHMARKS)
    rows: list[dict] = []
    for name in wanted:
        print(f"running {name} ...", flush=True)
        lines, seconds, output = run_one(name, [] if args.full else ["--quick"], args.timeout)
        if args.verbose:
            print(output)
        for label, values in lines:
            rows.append({"benchmark": name, "label": label, "values": values, "seconds": seconds})
        print(f"  done in {seconds:.0f} s", flush=True)
    print()
    print(f"{'benchmark':<14}{'s':>6}  {'case':<38} ratios")
    for name in wanted:
        print(f"# {name}: {meaning.get(name, '')}")
        for row in (r for r in rows if r["benchmark"] == name):
            print(f"{name:<14}{row['seconds']:>6.0f}  {row['label'][:38]:<38} {row['values']}")
    return rows


if __name__ == "__main__":
    main()
