"""Trivial and classical trajectory baselines that every reported ATE is compared with.

``constant_velocity(N)`` drives straight ahead at constant speed; ``opencv_vo(sequence)`` is a classical
monocular visual odometry (KLT tracks, essential matrix, unit steps). Both have no scale: evaluate them
under Sim(3). They are scored with every network by :func:`gpa_adapt.adapt.evaluate.evaluate_baselines`.
"""

from gpa_adapt.baselines.monocular_vo import STEP_STATUSES, VOResult, opencv_vo
from gpa_adapt.baselines.params import VOParams
from gpa_adapt.baselines.registry import (
    BASELINES,
    BaselineRun,
    baseline_trajectory,
    evaluate_baseline,
    list_baselines,
    run_baseline,
)
from gpa_adapt.baselines.trivial import constant_velocity

__all__ = [
    "BASELINES",
    "STEP_STATUSES",
    "BaselineRun",
    "VOParams",
    "VOResult",
    "baseline_trajectory",
    "constant_velocity",
    "evaluate_baseline",
    "list_baselines",
    "opencv_vo",
    "run_baseline",
]
