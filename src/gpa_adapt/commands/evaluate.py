"""``gpa-adapt eval``: trajectory files (:func:`gpa_adapt.metrics.evaluate_files`, or a baseline's score)
and predicted depth maps (:func:`gpa_adapt.metrics.evaluate_depth_files`) against ground truth."""

from __future__ import annotations

import argparse
import json

from gpa_adapt.commands.common import arg
from gpa_adapt.errors import ConfigError

__all__ = ["ARGUMENTS", "HELP", "run"]

HELP = "ATE/RPE of a trajectory file (or of a baseline), or depth errors of depth maps, against ground truth"
ARGUMENTS = (
    arg("--gt", help="ground-truth trajectory (KITTI or TUM file)"),
    arg("--est", help="estimated trajectory (KITTI or TUM file)"),
    arg("--baseline", help="score a baseline instead: constant_velocity or opencv_vo (needs --sequence)"),
    arg(
        "--sequence",
        help="the sequence a --baseline runs on, or whose ground-truth depth --depth is scored on",
    ),
    arg("--align", default="sim3", choices=["sim3", "se3", "scale", "none"], help="alignment (default sim3)"),
    arg("--format", choices=["kitti", "tum"], help="file format of both files (default: detected)"),
    arg("--depth", help="folder of predicted depth maps (predict's depth/: 16-bit mm PNG or .npy)"),
    arg(
        "--gt-depth",
        help="folder of KITTI annotated depth PNGs (m x 256) for --depth (instead of --sequence)",
    ),
    arg(
        "--depth-scaling",
        default="median",
        choices=["median", "sequence", "none"],
        help="--depth: per-frame median ratio (default), one ratio per sequence, or metric as is",
    ),
    arg("--crop", choices=["garg", "eigen"], help="--depth: KITTI evaluation crop (default none)"),
    arg("--max-depth", type=float, default=80.0, help="--depth: largest ground truth scored (default 80 m)"),
    arg("--json", action="store_true", help="print the metrics as JSON"),
)


def run(args: argparse.Namespace) -> int:
    from gpa_adapt.metrics import (
        evaluate_depth_files,
        evaluate_files,
        format_depth_table,
        format_results_table,
    )

    results: dict = {}
    tables = []
    if args.baseline:
        if not args.sequence:
            raise ConfigError("--baseline needs --sequence S (the frames the baseline runs on)")
        if not args.gt:
            raise ConfigError("--baseline needs --gt GT (the ground-truth trajectory)")
        from gpa_adapt.baselines import evaluate_baseline

        results = evaluate_baseline(args.baseline, args.sequence, args.gt, align=args.align, fmt=args.format)
        tables.append(format_results_table(results))
    elif args.gt or not args.depth:
        if not args.gt:
            raise ConfigError("eval needs --gt GT (a trajectory file) or --depth DIR (depth maps)")
        if not args.est:
            raise ConfigError("eval needs --est EST (a trajectory file) or --baseline NAME --sequence S")
        results = evaluate_files(args.gt, args.est, align=args.align, fmt=args.format)
        tables.append(format_results_table(results))
    if args.depth:
        depth_sequence = None if args.baseline else args.sequence
        if bool(args.gt_depth) == bool(depth_sequence):
            raise ConfigError(
                "--depth needs one ground truth: --sequence S (a sequence with depth) or --gt-depth DIR"
            )
        depth = evaluate_depth_files(
            args.depth,
            sequence=depth_sequence,
            gt=args.gt_depth,
            scaling=args.depth_scaling,
            crop=args.crop,
            max_depth=args.max_depth,
        )
        results.update(depth)
        tables.append(format_depth_table(depth))
    print(json.dumps(results, indent=2) if args.json else "\n".join(tables))
    return 0
