"""``gpa-adapt eval``: :func:`gpa_adapt.metrics.evaluate_files` (or a baseline's score) against GT."""

from __future__ import annotations

import argparse
import json

from gpa_adapt.commands.common import arg
from gpa_adapt.errors import ConfigError

__all__ = ["ARGUMENTS", "HELP", "run"]

HELP = "ATE/RPE of a trajectory file (or of a baseline) against ground truth"
ARGUMENTS = (
    arg("--gt", required=True, help="ground-truth trajectory (KITTI or TUM file)"),
    arg("--est", help="estimated trajectory (KITTI or TUM file)"),
    arg("--baseline", help="score a baseline instead: constant_velocity or opencv_vo (needs --sequence)"),
    arg("--sequence", help="the sequence a --baseline runs on"),
    arg("--align", default="sim3", choices=["sim3", "se3", "scale", "none"], help="alignment (default sim3)"),
    arg("--format", choices=["kitti", "tum"], help="file format of both files (default: detected)"),
    arg("--json", action="store_true", help="print the metrics as JSON"),
)


def run(args: argparse.Namespace) -> int:
    from gpa_adapt.metrics import evaluate_files, format_results_table

    if args.baseline:
        if not args.sequence:
            raise ConfigError("--baseline needs --sequence S (the frames the baseline runs on)")
        from gpa_adapt.baselines import evaluate_baseline

        results = evaluate_baseline(args.baseline, args.sequence, args.gt, align=args.align, fmt=args.format)
    else:
        if not args.est:
            raise ConfigError("eval needs --est EST (a trajectory file) or --baseline NAME --sequence S")
        results = evaluate_files(args.gt, args.est, align=args.align, fmt=args.format)
    print(json.dumps(results, indent=2) if args.json else format_results_table(results))
    return 0
