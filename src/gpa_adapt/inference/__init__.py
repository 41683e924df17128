"""Windowed inference: windows -> one camera-to-world trajectory (streaming chaining or a Sim(3) pose
graph with overlap fusion and loop closure), depth and point cloud."""

from gpa_adapt.inference.adapters import (
    WindowPredictor,
    as_window_predictor,
    capture_descriptors,
    find_patch_embed,
    gem_descriptors,
    vggt_outputs_to_prediction,
)
from gpa_adapt.inference.chaining import (
    CHAIN_ALIGNS,
    OverlapFit,
    TrajectoryChainer,
    WindowGeometry,
    chain_windows,
    fit_overlap,
    fit_overlap_poses,
)
from gpa_adapt.inference.graph_prediction import FrameReader
from gpa_adapt.inference.loops import LoopCandidate, LoopCheck, LoopClosure, LoopVerifier, loop_candidates
from gpa_adapt.inference.outputs import LOOPS_HEADER, PlyWriter, read_depth_png, write_depth, write_loops
from gpa_adapt.inference.plotting import (
    colorize_depth,
    colorize_error,
    plot_trajectories_topdown,
    save_depth_comparison,
    save_depth_strip,
)
from gpa_adapt.inference.pose_graph import LOOP_KERNELS, PoseGraph
from gpa_adapt.inference.predict import default_overlap, predict_trajectory, run_prediction
from gpa_adapt.inference.types import (
    ChainedFrame,
    LoopEdge,
    LoopRecord,
    TrajectoryPrediction,
    WindowPrediction,
)

__all__ = [
    "CHAIN_ALIGNS",
    "LOOPS_HEADER",
    "LOOP_KERNELS",
    "ChainedFrame",
    "FrameReader",
    "LoopCandidate",
    "LoopCheck",
    "LoopClosure",
    "LoopEdge",
    "LoopRecord",
    "LoopVerifier",
    "OverlapFit",
    "PlyWriter",
    "PoseGraph",
    "TrajectoryChainer",
    "TrajectoryPrediction",
    "WindowGeometry",
    "WindowPrediction",
    "WindowPredictor",
    "as_window_predictor",
    "capture_descriptors",
    "chain_windows",
    "colorize_depth",
    "colorize_error",
    "default_overlap",
    "find_patch_embed",
    "fit_overlap",
    "fit_overlap_poses",
    "gem_descriptors",
    "loop_candidates",
    "plot_trajectories_topdown",
    "predict_trajectory",
    "read_depth_png",
    "run_prediction",
    "save_depth_comparison",
    "save_depth_strip",
    "vggt_outputs_to_prediction",
    "write_depth",
    "write_loops",
]
