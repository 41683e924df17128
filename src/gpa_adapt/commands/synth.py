"""``gpa-adapt synth``: :func:`gpa_adapt.synth.render_sequence` written in the KITTI layout."""

from __future__ import annotations

import argparse
from pathlib import Path

from gpa_adapt.commands.common import arg, parse_size

__all__ = ["ARGUMENTS", "HELP", "SYNTH_ROUTES", "run"]

SYNTH_ROUTES = ("mixed", "straight", "curves", "junctions", "hills", "loop")
"""``gpa_adapt.synth.ROUTES``, spelled out so that ``--help`` does not import the renderer (tested equal)."""

HELP = "render a synthetic street sequence in the KITTI layout"
ARGUMENTS = (
    arg("out", help="dataset root: OUT/sequences/NAME and OUT/poses/NAME.txt are written"),
    arg("--preset", default="clear", help="clear, urban, snow or dusk (default clear)"),
    arg("--route", default="mixed", choices=SYNTH_ROUTES, help="route of the drive (default mixed)"),
    arg("--frames", type=int, default=100, help="number of frames (default 100)"),
    arg("--size", type=parse_size, default=(128, 416), help="HEIGHTxWIDTH (default 128x416)"),
    arg("--seed", type=int, default=0, help="random seed (default 0)"),
    arg("--name", default="00", help="sequence name (default 00)"),
)


def run(args: argparse.Namespace) -> int:
    from gpa_adapt.synth import render_sequence, write_kitti

    sequence = render_sequence(args.preset, args.frames, size=args.size, seed=args.seed, route=args.route)
    folder = write_kitti(sequence, Path(args.out), args.name)
    print(f"wrote {folder} (open it with kitti:{folder})")
    return 0
