"""``gpa-adapt list-terms``: :func:`gpa_adapt.losses.list_loss_terms`."""

from __future__ import annotations

import argparse

__all__ = ["ARGUMENTS", "HELP", "run"]

HELP = "registered loss terms (built-ins and plugins)"
ARGUMENTS = ()


def run(args: argparse.Namespace) -> int:
    from gpa_adapt.losses import list_loss_terms

    print("\n".join(list_loss_terms()))
    return 0
