"""A stand-in third-party package exposing a loss term through the ``gpa_adapt.loss_terms`` entry point."""

from __future__ import annotations


def mean_depth(ctx, target: float = 0.0):
    """Scalar term: squared distance of the mean depth from ``target``."""
    return (ctx.batch.depth.mean() - target) ** 2


mean_depth.kind = "scalar"
