"""PoseGraph: exact recovery from oracle windows, overlap fusion, loop closure and rejection.

The back-end proof runs on real ground truth (KITTI 09, which returns to its start): noisy windows
with an unknown scale each and a systematic yaw bias (noise model: tests/pose_graph_oracle.py), loop
edges from GT revisits, and 10 % (and 30 %) wrong loops joining places more than 200 m apart.
"""

from __future__ import annotations

import math

import pytest
import torch

from gpa_adapt.errors import ConfigError, DataError
from gpa_adapt.geometry.se3 import make_se3, se3_inverse, so3_exp
from gpa_adapt.inference import PoseGraph, WindowPrediction, chain_windows
from gpa_adapt.inference.loop_selection import ChainUncertainty, _sim_parts, select_loops
from gpa_adapt.metrics import evaluate_trajectories
from gpa_adapt.trajectory_io import load_trajectory
from pose_graph_oracle import (
    DEPTH_K,
    KITTI_09,
    city_drive,
    in_home_units,
    loop_edges,
    noisy_windows,
    oracle_case,
    window_depth,
    window_ids,
    wrong_loop_edges,
)
from test_inference_chaining import gt_trajectory, oracle_stream


def ate(gt: torch.Tensor, est: torch.Tensor) -> float:
    return evaluate_trajectories(gt, est, align="sim3", kitti=False)["ate.rmse"]


def scaled_windows(gt: torch.Tensor, size: int = 10, overlap: int = 3, seed: int = 0):
    """Exact GT windows, each in its own random scale: ``[(ids, poses, scale)]``."""
    gen = torch.Generator().manual_seed(seed)
    out = []
    for ids in window_ids(len(gt), size, overlap):
        scale = math.exp(float(torch.empty(()).uniform_(math.log(0.2), math.log(5.0), generator=gen)))
        rel = se3_inverse(gt[ids[0]]) @ gt[ids]
        rel[:, :3, 3] *= scale
        out.append((ids, rel, scale))
    return out


def circle(n: int, radius: float = 20.0, laps: float = 1.0) -> torch.Tensor:
    """Camera driving ``laps`` times round a circle (x-z plane, looking along the road), ``(n, 4, 4)``."""
    a = torch.linspace(0, 2 * math.pi * laps, n + 1, dtype=torch.float64)[:-1]
    R = so3_exp(torch.stack([0 * a, -a, 0 * a], dim=-1))
    t = torch.stack([radius * (torch.cos(a) - 1), 0 * a, radius * torch.sin(a)], dim=-1)
    return make_se3(R, t)


# ---------------------------------------------------------------------- exact oracles


def test_pose_only_windows_recover_gt_exactly():
    gt = gt_trajectory(40)
    windows = scaled_windows(gt)
    graph = PoseGraph()
    for ids, poses, _ in windows:
        graph.add_window(ids, poses)
    est = graph.optimize()
    assert graph.frame_ids.tolist() == list(range(40))
    torch.testing.assert_close(est[0], torch.eye(4, dtype=torch.float64))
    # the world is the first frame's camera in the first window's units
    torch.testing.assert_close(est[:, :3, :3], gt[:, :3, :3], atol=1e-9, rtol=0)
    torch.testing.assert_close(est[:, :3, 3] / windows[0][2], gt[:, :3, 3], atol=1e-8, rtol=0)
    for k, (ids, poses, scale) in enumerate(windows):  # window k's own coordinates -> world
        world = graph.window_to_world(k).apply_poses(poses)
        torch.testing.assert_close(world[:, :3, 3] / windows[0][2], gt[ids, :3, 3], atol=1e-8, rtol=0)
        assert float(graph.window_to_world(k).s) == pytest.approx(windows[0][2] / scale, rel=1e-9)


@pytest.mark.parametrize("align", ["sim3", "depth"])
def test_depth_windows_match_chaining_and_gt(align):
    gt, stream = oracle_stream(overlap=3)
    graph = PoseGraph(align)
    for ids, pred in stream:
        graph.add_window(ids, pred.poses, pred.depth, pred.conf, pred.intrinsics)
    est = graph.optimize()
    chained = torch.stack([f.pose for f in chain_windows(stream, align=align)])
    torch.testing.assert_close(est, chained, atol=1e-5, rtol=0)
    assert ate(gt, est) < 1e-4
    # depth scales: graph depth_scale is the home window's median depth
    ids0, pred0 = stream[0]
    assert graph.depth_scale(ids0[0]) == pytest.approx(float(pred0.depth[0].double().median()), rel=1e-6)


def test_overlap_fusion_averages_the_windows_holding_a_frame():
    gt = gt_trajectory(16)
    gen = torch.Generator().manual_seed(1)
    graph = PoseGraph()
    windows = []
    for ids in ([0, 1, 2, 3, 4, 5], [3, 4, 5, 6, 7, 8, 9], [8, 9, 10, 11, 12, 13, 14, 15]):
        rel = se3_inverse(gt[ids[0]]) @ gt[ids]
        noise = so3_exp(torch.randn(len(ids), 3, generator=gen, dtype=torch.float64) * 0.01)
        rel[:, :3, :3] = rel[:, :3, :3] @ noise
        rel[:, :3, 3] += torch.randn(len(ids), 3, generator=gen, dtype=torch.float64) * 0.02
        rel = se3_inverse(rel[:1]) @ rel  # still relative to the window's first frame
        windows.append((ids, rel))
        graph.add_window(ids, rel)
    est = graph.optimize()
    for f in range(16):
        holders = [(k, ids.index(f)) for k, (ids, _) in enumerate(windows) if f in ids]
        world = [graph.window_to_world(k).apply_poses(windows[k][1][row]) for k, row in holders]
        expected_t = torch.stack([w[:3, 3] for w in world]).mean(0)
        torch.testing.assert_close(est[f, :3, 3], expected_t, atol=1e-9, rtol=0)
        mean_R = torch.stack([w[:3, :3] for w in world]).sum(0)
        U, _, Vh = torch.linalg.svd(mean_R)
        torch.testing.assert_close(est[f, :3, :3], U @ Vh, atol=1e-9, rtol=0)
    # frames 3..5 and 8, 9 are held twice and their two estimates differed: fusion moved them
    assert len([f for f in range(16) if sum(f in ids for ids, _ in windows) > 1]) == 5


def exact_loop_closure(gt, windows, pairs):
    """ATE of the graph of ``windows`` (``(ids, poses, scale)``, pose-only) without and with exact loops
    between the frame ``pairs`` (GT relative poses in the home windows' units), and the closed graph."""
    home = {}
    for ids, _, scale in windows:
        for f in ids:
            home.setdefault(f, scale)
    results = {}
    for with_loops in (False, True):
        graph = PoseGraph()
        for ids, poses, _ in windows:
            graph.add_window(ids, poses)
        if with_loops:
            for i, j in pairs:
                graph.add_loop(i, j, in_home_units(se3_inverse(gt[i]) @ gt[j], home[i], home[j]))
        results[with_loops] = ate(gt, graph.optimize())
    return results[False], results[True], graph


def test_exact_loops_close_a_circle_with_scale_drift():
    """Windows with a scale error that compounds round a circle: one true revisit (two loops at the
    end) removes the drift; loops follow the home-window-units convention of add_loop."""
    gt = circle(120)
    windows = scaled_windows(gt, seed=3)
    drifted = []
    for k, (ids, poses, scale) in enumerate(windows):
        bent = poses.clone()
        bent[:, :3, 3] *= 1.03**k  # each window 3 % larger than its scale says: scale drift
        yaw = so3_exp(torch.tensor([0.0, 0.004, 0.0], dtype=torch.float64))
        for n in range(1, len(ids)):  # and a yaw bias of 0.004 rad per frame
            bent[n, :3, :3] = bent[n, :3, :3] @ torch.linalg.matrix_power(yaw, n)
        drifted.append((ids, bent, scale * 1.03**k))
    chain, closed, graph = exact_loop_closure(gt, drifted, [(2, 118), (5, 115)])
    assert [lp.accepted for lp in graph.loops] == [True, True]
    assert closed < chain / 10, (chain, closed)


def test_known_yaw_drift_closed_to_a_stated_tolerance():
    """1.25 laps of a 30 m circle in exact windows (each at its own unknown scale) but for a known
    systematic drift: every step turns 0.002 rad (0.11 deg) too far. The chain ends 100 deg off and
    4.1 m ATE from the truth; 17 exact loops over the last quarter lap spread the closure over the
    edges, and since the drift is the same on every edge that is the right correction: 0.26 m ATE
    (what is left is the bend inside each window, which the graph keeps rigid)."""
    gt = circle(250, radius=30.0, laps=1.25)
    bias = so3_exp(torch.tensor([0.0, 0.002, 0.0], dtype=torch.float64))
    gen = torch.Generator().manual_seed(0)
    windows = []
    for ids in window_ids(len(gt), 10, 3):
        steps = se3_inverse(gt[ids[:-1]]) @ gt[ids[1:]]
        steps[:, :3, :3] = steps[:, :3, :3] @ bias
        poses = [torch.eye(4, dtype=torch.float64)]
        for step in steps:
            poses.append(poses[-1] @ step)
        scale = math.exp(float(torch.empty(()).uniform_(math.log(0.2), math.log(5.0), generator=gen)))
        poses = torch.stack(poses)
        poses[:, :3, 3] *= scale
        windows.append((ids, poses, scale))
    chain, closed, graph = exact_loop_closure(gt, windows, [(i, i + 200) for i in range(0, 50, 3)])
    assert all(lp.accepted for lp in graph.loops)
    assert 3.5 < chain < 5.0, chain
    assert closed < 0.35, closed  # 1.2 % of the radius, 16x better than the chain


def test_staged_initial_guess_survives_a_stop():
    """Pose-only windows of an 1,100-frame drive with two long stops (oracle noise, 38 loops from GT
    revisits, some across a stop): standing still, a window's poses fix no scale, so the chain's scale
    after a stop is far off and Levenberg-Marquardt from the chain folds the map into a wrong minimum
    (no better than the chain); from the staged guess the same graph closes the loops."""
    case = oracle_case(city_drive(1100, 22, blocks=2, stop_prob=0.15), seed=0)
    gains = {}
    for init in ("chain", "staged"):
        chained = PoseGraph(init=init)
        closed = PoseGraph(init=init)
        for w in case.windows:
            chained.add_window(w.frame_ids, w.poses)
            closed.add_window(w.frame_ids, w.poses)
        for i, j, relative in case.true:
            closed.add_loop(i, j, relative)
        gains[init] = ate(case.gt, chained.optimize()) / ate(case.gt, closed.optimize())
    assert gains["chain"] < 1.5 and gains["staged"] > 4, gains


@pytest.mark.parametrize("wrong_fraction", [0.1, 0.3])
def test_wrong_loops_rejected_on_a_city_drive(wrong_fraction):
    """A 1,600-frame drive round a street grid (pose-only oracle windows, 168 loops from GT revisits in
    both directions) with 10 % or 30 % wrong loops (places more than 200 m apart claimed to be a few
    metres apart): every wrong loop is refused, almost every true one kept, and the trajectory is the
    one the true loops alone give."""
    case = oracle_case(city_drive(1600, 25, blocks=2), seed=0, wrong_fraction=wrong_fraction)
    results = {}
    for name, loops in (("none", []), ("true", case.true), ("mixed", case.true + case.wrong)):
        graph = PoseGraph()
        for w in case.windows:
            graph.add_window(w.frame_ids, w.poses)
        for i, j, relative in loops:
            graph.add_loop(i, j, relative)
        results[name] = ate(case.gt, graph.optimize())
    accepted = [bool(lp.accepted) for lp in graph.loops]
    assert not any(accepted[len(case.true) :])
    assert sum(accepted[: len(case.true)]) >= 0.95 * len(case.true)
    assert results["none"] / results["true"] > 6, results
    assert results["mixed"] < 1.1 * results["true"], results


def test_noise_model_is_pooled_from_the_overlaps():
    """Windows with known per-step noise (0.05 deg rotation, 2 cm translation per axis, no bias): the
    graph's pooled per-step estimates (``stats``, in the output's units) come back within 25 %."""
    gt = city_drive(600, 3, blocks=2)
    windows = noisy_windows(gt, seed=0, bias_deg=0.0)
    graph = PoseGraph()
    for w in windows:
        graph.add_window(w.frame_ids, w.poses)
    graph.optimize()
    assert graph.stats["rotation_per_step"] == pytest.approx(math.radians(0.05), rel=0.25)
    assert graph.stats["centre_per_step"] == pytest.approx(0.02 * windows[0].scale, rel=0.25)


# ---------------------------------------------------------------------- loop selection


def straight(n: int, step: float = 1.0) -> torch.Tensor:
    poses = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    poses[:, 2, 3] = step * torch.arange(n, dtype=torch.float64)
    return poses


def test_select_loops_drift_support_and_consistency():
    """A straight road, one frame a metre, windows of 10 frames (window path 9 m): loops 0, 1 are a
    supported true pair (the chain drifted 5 m over 300 m), 2 is the same revisit asking for another
    correction (near 0 and 1 but consistent with neither: no support), 3 is a lone loop, 4 says that
    frames 150 m apart are one place (a correction of the whole distance travelled: drift)."""
    C = straight(400)
    travelled = C[:, 2, 3]
    window = torch.arange(400) // 10
    identity = torch.eye(4, dtype=torch.float64)

    def rel(i, j, offset=0.0):
        T = se3_inverse(C[i]) @ C[j]
        T[2, 3] += offset
        return T

    loops = [(10, 310, -5.0), (20, 320, -5.2), (15, 315, 30.0), (120, 380, -3.0), (200, 350, None)]
    relative = torch.stack([identity if off is None else rel(i, j, off) for i, j, off in loops])
    i = torch.tensor([lp[0] for lp in loops])
    j = torch.tensor([lp[1] for lp in loops])
    args = (C[i], C[j], relative, window[i], window[j], travelled[i], travelled[j], 9.0)
    selection = select_loops(*args)
    assert selection.reasons == ["accepted", "accepted", "unsupported", "unsupported", "drift"]
    assert selection.accepted == [0, 1]
    assert selection.correction[4].item() == pytest.approx(150 / 150)
    # lone loops allowed, no drift test: the contradicting one conflicts with two and is dropped, not
    # the pair; loop 4 conflicts with loop 3 near it (a tie: the later one goes)
    selection = select_loops(*args, min_support=1, max_drift=None)
    assert selection.reasons == ["accepted", "accepted", "inconsistent", "accepted", "inconsistent"]


def test_select_loops_trust_an_uncertain_chain_less():
    """A straight road whose chain shrank 10x after frame 200 (pose-only windows through a stop fix no
    scale): two consistent true loops from before the stop to after it ask to move camera 250 by 45 m
    over the 55.5 m the shrunk chain travelled, beyond the distance prior (0.5 of 55.5 + 2 x 9 m). With
    the chain's uncertainty, where the three edges of the stop carry a log-scale sigma of 1 (no scale),
    they are accepted; a chain that claims to be sure of its scale still refuses them."""
    C = straight(400)
    shrunk = C.clone()
    shrunk[200:, 2, 3] = 200 + (shrunk[200:, 2, 3] - 200) / 10
    shrunk[200:, :3, :3] /= 10  # Sim(3) camera-to-world: camera units are 10x smaller in the world
    window = torch.arange(400) // 10
    travelled = shrunk[:, 2, 3]
    i, j = torch.tensor([150, 155]), torch.tensor([250, 255])
    relative = se3_inverse(C[i]) @ C[j]  # the true relative poses, unit scale on both sides
    args = (shrunk[i], shrunk[j], relative, window[i], window[j], travelled[i], travelled[j], 9.0)
    assert select_loops(*args).reasons == ["drift", "drift"]
    nodes = shrunk[::10]
    sigmas = torch.full((39, 7), 1e-3, dtype=torch.float64)
    sure = ChainUncertainty.from_edges(sigmas, _sim_parts(nodes)[0], nodes[1:, :3, 3])
    assert select_loops(*args, sure, torch.zeros(2)).reasons == ["drift", "drift"]
    sigmas[17:20, 6] = 1.0  # the edges into windows 18..20, standing still: no scale
    unsure = ChainUncertainty.from_edges(sigmas, _sim_parts(nodes)[0], nodes[1:, :3, 3])
    assert select_loops(*args, unsure, torch.zeros(2)).reasons == ["accepted", "accepted"]


# ---------------------------------------------------------------------- KITTI 09 oracle


def kitti_case(seed: int, wrong_fraction: float, depth: bool):
    gt = torch.from_numpy(load_trajectory(KITTI_09).poses)
    windows = noisy_windows(gt, seed=seed)
    true = loop_edges(gt, windows, seed)
    wrong = wrong_loop_edges(gt, windows, math.ceil(wrong_fraction * len(true)), seed)

    def graph_with(loops):
        graph = PoseGraph()
        for w in windows:
            extra = (window_depth(w), None, DEPTH_K) if depth else ()
            graph.add_window(w.frame_ids, w.poses, *extra)
        for i, j, relative in loops:
            graph.add_loop(i, j, relative)
        return graph, graph.optimize()

    return gt, windows, true, wrong, graph_with


def check_kitti(seed: int, wrong_fraction: float, depth: bool) -> dict[str, float]:
    gt, _, true, wrong, graph_with = kitti_case(seed, wrong_fraction, depth)
    assert len(true) >= 5 and len(wrong) >= 1
    _, plain = graph_with([])
    graph, closed = graph_with(true)
    assert all(lp.accepted for lp in graph.loops), [lp.reason for lp in graph.loops]
    graph, mixed = graph_with(true + wrong)
    assert [lp.accepted for lp in graph.loops] == [True] * len(true) + [False] * len(wrong)
    result = {"plain": ate(gt, plain), "loops": ate(gt, closed), "wrong": ate(gt, mixed)}
    assert result["loops"] < result["plain"] / 5, result
    assert result["wrong"] == pytest.approx(result["loops"], rel=1e-6), result
    return result


@pytest.mark.kitti
@pytest.mark.skipif(not KITTI_09.is_file(), reason=f"KITTI 09 ground truth not found at {KITTI_09}")
def test_kitti09_oracle_loop_closure():
    """Seed 0 of the noise model: chaining drifts to ~74 m ATE; the true loops (the revisit of the
    start at the end, 0.1 deg / 5 cm noise) cut it more than 5x, and with 10 % wrong loops mixed in
    every wrong one is refused, so the result is the same."""
    check_kitti(0, 0.1, depth=False)


@pytest.mark.kitti
@pytest.mark.skipif(not KITTI_09.is_file(), reason=f"KITTI 09 ground truth not found at {KITTI_09}")
def test_kitti09_graph_without_loops_is_chaining():
    """With depth, the loop-free graph is the chainer's trajectory up to overlap fusion (same edges)."""
    gt, windows, _, _, graph_with = kitti_case(0, 0.0, depth=True)
    _, plain = graph_with([])
    stream = [(w.frame_ids, WindowPrediction(w.poses, window_depth(w), None, DEPTH_K)) for w in windows]
    chained = torch.stack([f.pose for f in chain_windows(stream)])
    assert abs(ate(gt, plain) - ate(gt, chained)) < 0.01 * ate(gt, chained)
    assert float((plain[:, :3, 3] - chained[:, :3, 3]).norm(dim=-1).max()) < 0.5


@pytest.mark.slow
@pytest.mark.kitti
@pytest.mark.skipif(not KITTI_09.is_file(), reason=f"KITTI 09 ground truth not found at {KITTI_09}")
@pytest.mark.parametrize("seed", [1, 2, 3, 4])
@pytest.mark.parametrize("wrong_fraction", [0.1, 0.3])
def test_kitti09_oracle_more_seeds(seed, wrong_fraction):
    check_kitti(seed, wrong_fraction, depth=False)


@pytest.mark.slow
@pytest.mark.kitti
@pytest.mark.skipif(not KITTI_09.is_file(), reason=f"KITTI 09 ground truth not found at {KITTI_09}")
def test_kitti09_oracle_depth_edges():
    check_kitti(1, 0.1, depth=True)


# ---------------------------------------------------------------------- bad input


def test_pose_graph_bad_input():
    gt = gt_trajectory(20)
    poses = se3_inverse(gt[:1]) @ gt[:10]
    graph = PoseGraph()
    graph.add_window(list(range(10)), poses)
    with pytest.raises(DataError, match="shares no frame with the previous window"):
        graph.add_window(list(range(10, 20)), poses)
    with pytest.raises(DataError, match=r"shares 1 frame\(s\).*needs at least 2"):
        graph.add_window(list(range(9, 19)), poses)
    with pytest.raises(DataError, match=r"must be a finite \(S=3, 4, 4\)"):
        graph.add_window([1, 2, 3], poses)
    with pytest.raises(DataError, match="frame 99 is in no window"):
        graph.add_loop(0, 99, torch.eye(4, dtype=torch.float64))
    graph.add_window(list(range(7, 17)), se3_inverse(gt[7:8]) @ gt[7:17])
    with pytest.raises(DataError, match="not a similarity"):
        graph.add_loop(0, 16, torch.diag(torch.tensor([1.0, 2.0, 1.0, 1.0], dtype=torch.float64)))
    with pytest.raises(DataError, match="both frames belong to window 0"):
        graph.add_loop(0, 5, torch.eye(4, dtype=torch.float64))
    with pytest.raises(DataError, match="weight must be a positive number"):
        graph.add_loop(0, 16, torch.eye(4, dtype=torch.float64), weight=0.0)
    with pytest.raises(DataError, match="needs intrinsics"):
        PoseGraph().add_window(list(range(10)), poses, torch.ones(10, 4, 5))
    with pytest.raises(ConfigError, match="loop_kernel must be one of"):
        PoseGraph(loop_kernel="tukey")
    for name in ("information", "init", "group"):
        with pytest.raises(ConfigError, match=f"{name} must be one of"):
            PoseGraph(**{name: "best"})
    with pytest.raises(ConfigError, match="min_support must be an integer"):
        PoseGraph(min_support=2.5)
    with pytest.raises(ConfigError, match="max_drift must be a positive number"):
        PoseGraph(max_drift=0)
    with pytest.raises(DataError, match="no windows"):
        PoseGraph().optimize()
    with pytest.raises(DataError, match="needs optimize"):
        graph.window_to_world(0)


def test_optimize_runs_single_threaded_and_restores_the_setting():
    """The solve is many small tensor ops: one intra-op thread inside, the caller's setting after."""
    gt = gt_trajectory(20)
    graph = PoseGraph()
    for ids, poses, _ in scaled_windows(gt):
        graph.add_window(ids, poses)
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        graph.optimize()
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(previous)
