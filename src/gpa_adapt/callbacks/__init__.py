"""Training callbacks: periodic chained-inference evaluation with ATE / RPE logging and plots."""

from gpa_adapt.callbacks.trajectory_eval import TrajectoryEvalCallback
from gpa_adapt.inference.plotting import plot_trajectories_topdown, save_depth_strip

__all__ = ["TrajectoryEvalCallback", "plot_trajectories_topdown", "save_depth_strip"]
