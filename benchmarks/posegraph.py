"""Pose-graph back end: solve time of a 4,000-frame graph with loops, and an ablation of its accuracy.

Default run: a synthetic looping drive (laps round a rounded-rectangle block, ~0.9 m per frame, so
KITTI 00's length and several revisits of every street) cut into windows of 10 frames sharing 3, each
with the oracle noise model of ``tests/pose_graph_oracle.py`` (per-frame rotation and translation
noise, a yaw bias, an unknown scale per window) and a small depth map. Loop edges come from GT
revisits (one per 25 frames of revisit, like VGGT-Long's NMS, with noise) plus 10 % wrong loops
joining places more than 200 m apart. Measured in this process, on the same windows: chaining alone
(``chain_windows``, the depth Sim(3) between consecutive windows), then the pose graph: building it
(``add_window``: the same depth fits) and ``optimize`` (loop selection, staged initial guess,
Levenberg-Marquardt, residual gate) with and without loops; ``solve_s`` is ``optimize`` alone, wall
clock, and ``solve_cpu_s`` the CPU time it took (all threads: on a machine shared with other jobs the
wall clock also counts the time others had the cores).

``--ablate``: the accuracy of loop closure on the oracle, ATE without loops over ATE with them, for
the graph with each ingredient switched on or off in turn and two plain Gaussian graphs (every loop
accepted, no kernel, the windows' fit residuals as information, LM from the chain: one Sim(3), one
SE(3) with each window's scale held at the chain's). Sequences: KITTI 09 (real GT from
``../shared/data``, when present), any KITTI-format GT files given with ``--gt``, and synthetic city
drives with revisits, half of them with stops (``city_drive``); noise seeds 0 and 1; clean loops and
10 % wrong loops (30 % for the default graph).

``--backends`` runs the KITTI 09 oracle through the same graph with a pypose Levenberg-Marquardt
instead of gtsam (needs ``pip install pypose``; slow: minutes).

    python benchmarks/posegraph.py                         # 4,000 frames, 2 threads
    python benchmarks/posegraph.py --quick                 # 1,200 frames
    python benchmarks/posegraph.py --ablate                # the ablation table (about 20 min)
    python benchmarks/posegraph.py --ablate --quick        # KITTI 09 and four drives
    python benchmarks/posegraph.py --ablate --gt 00.txt --gt 05.txt --no-synthetic
    python benchmarks/posegraph.py --backends              # + gtsam vs pypose on KITTI 09 (seed 0)
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))  # the oracle noise model lives with the tests

import pose_graph_oracle as oracle  # noqa: E402

DRIVES = [  # (frames, blocks, stop probability, seed) of city drives that revisit streets
    (1100, 2, 0.0, 20), (1100, 2, 0.0, 21), (1100, 2, 0.15, 22), (1100, 2, 0.15, 23),
    (1600, 2, 0.0, 24), (1600, 2, 0.0, 25), (1600, 2, 0.15, 26), (1600, 2, 0.15, 27),
    (2700, 3, 0.0, 28), (2700, 3, 0.0, 29), (2700, 3, 0.15, 30), (2700, 3, 0.15, 31),
    (4500, 4, 0.0, 32), (4500, 4, 0.0, 33), (4500, 4, 0.15, 34), (4500, 4, 0.15, 35),
]  # fmt: skip
QUICK_DRIVES = [DRIVES[3], DRIVES[5], DRIVES[10], DRIVES[15]]

PLAIN = {"information": "residual", "init": "chain", "max_drift": None, "min_support": 1,
         "tolerance": 1e12, "residual_gate": None}  # fmt: skip
MAIN_BEFORE = {"information": "residual", "init": "chain", "loop_kernel": "huber", "rescale": True,
               "residual_gate": None}  # fmt: skip
METHODS = {  # name: PoseGraph options
    "plain Gaussian Sim(3)": PLAIN,
    "plain Gaussian SE(3)": {**PLAIN, "group": "se3"},
    "plain Sim(3), walk information": {**PLAIN, "information": "walk"},
    "plain Sim(3), staged init": {**PLAIN, "init": "staged"},
    "old ingredients (residual info, chain init, Huber, rescale, no gate)": MAIN_BEFORE,
    "default": {},
    "default - staged init (LM from the chain)": {"init": "chain"},
    "default - walk information (fit residuals)": {"information": "residual"},
    "default + Huber on loops": {"loop_kernel": "huber"},
    "default + variance-component rescaling": {"rescale": True},
    "default - residual gate": {"residual_gate": None},
    "default - drift test": {"max_drift": None},
}


def block_laps(frames: int, step: float = 0.9, width: float = 240.0, depth: float = 160.0) -> torch.Tensor:
    """Camera-to-world poses ``(frames, 4, 4)`` driving laps round a block with 20 m corner radius."""
    from gpa_adapt.geometry.se3 import make_se3, so3_exp

    r = 20.0
    straight = [width - 2 * r, depth - 2 * r, width - 2 * r, depth - 2 * r]
    lap = sum(straight) + 2 * math.pi * r
    s = torch.arange(frames, dtype=torch.float64) * step % lap
    heading = torch.zeros_like(s)
    x, z = torch.zeros_like(s), torch.zeros_like(s)
    pos, head, start = torch.zeros(2, dtype=torch.float64), 0.0, 0.0
    pieces = []
    for length in straight:
        pieces.append(("line", start, length, pos.clone(), head))
        pos = pos + length * torch.tensor([math.sin(head), math.cos(head)], dtype=torch.float64)
        start += length
        pieces.append(("arc", start, math.pi / 2 * r, pos.clone(), head))
        centre = pos + r * torch.tensor([math.cos(head), -math.sin(head)], dtype=torch.float64)
        head += math.pi / 2
        pos = centre - r * torch.tensor([math.cos(head), -math.sin(head)], dtype=torch.float64)
        start += math.pi / 2 * r
    for kind, s0, length, p0, h0 in pieces:
        m = (s >= s0) & (s < s0 + length)
        u = s[m] - s0
        if kind == "line":
            x[m], z[m], heading[m] = p0[0] + u * math.sin(h0), p0[1] + u * math.cos(h0), h0
        else:
            c = p0 + r * torch.tensor([math.cos(h0), -math.sin(h0)], dtype=torch.float64)
            h = h0 + u / r
            x[m], z[m], heading[m] = c[0] - r * torch.cos(h), c[1] + r * torch.sin(h), h
    R = so3_exp(torch.stack([0 * s, heading, 0 * s], dim=-1))
    return make_se3(R, torch.stack([x, 0 * s, z], dim=-1))


def ate(gt: torch.Tensor, est: torch.Tensor) -> float:
    from gpa_adapt.metrics import evaluate_trajectories

    return evaluate_trajectories(gt, est, align="sim3", kitti=False)["ate.rmse"]


def build_graph(windows, loops, depth: bool, **options):
    from gpa_adapt.inference import PoseGraph

    graph = PoseGraph(**options)
    for w in windows:
        extra = (oracle.window_depth(w), None, oracle.DEPTH_K) if depth else ()
        graph.add_window(w.frame_ids, w.poses, *extra)
    for i, j, relative in loops:
        graph.add_loop(i, j, relative)
    return graph


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def cpu_timed(fn):
    """``fn()``, its wall seconds and this process's CPU seconds (all threads; robust to other jobs)."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def large_graph(frames: int, seed: int = 0) -> list[dict]:
    from gpa_adapt.inference import WindowPrediction, chain_windows

    gt = block_laps(frames)
    windows = oracle.noisy_windows(gt, seed=seed)
    true = oracle.loop_edges(gt, windows, seed, every=25, gap=200)
    wrong = oracle.wrong_loop_edges(gt, windows, math.ceil(0.1 * len(true)), seed, gap=200)
    stream = [
        (w.frame_ids, WindowPrediction(w.poses, oracle.window_depth(w), None, oracle.DEPTH_K))
        for w in windows
    ]
    chained, t_chain = timed(lambda: torch.stack([f.pose for f in chain_windows(stream)]))
    rows = [{"case": "chaining alone (depth Sim(3))", "total_s": t_chain, "ate_m": ate(gt, chained)}]
    for name, loops in (("no loops", []), ("true loops", true), ("true + 10 % wrong", true + wrong)):
        graph, t_build = timed(lambda loops=loops: build_graph(windows, loops, depth=True))
        poses, t_solve, cpu_solve = cpu_timed(graph.optimize)
        accepted = sum(bool(lp.accepted) for lp in graph.loops)
        rows.append(
            {
                "case": f"pose graph, {name}",
                "total_s": t_build + t_solve,
                "solve_s": t_solve,
                "solve_cpu_s": cpu_solve,
                "ate_m": ate(gt, poses),
                "loops": f"{accepted}/{len(loops)} accepted",
            }
        )
    for row in rows:
        row["total_over_chaining"] = row["total_s"] / t_chain
    print(f"{frames} frames, {len(windows)} windows, {len(true)} true + {len(wrong)} wrong loops")
    return rows


def _sequences(gt_files: list[str], synthetic: bool, quick: bool) -> list[tuple[str, torch.Tensor]]:
    out = []
    if oracle.KITTI_09.is_file():
        out.append(("KITTI 09", oracle.read_poses(oracle.KITTI_09)))
    else:
        print(f"KITTI 09 GT not found at {oracle.KITTI_09}: left out")
    out += [(Path(f).stem, oracle.read_poses(f)) for f in gt_files]
    if synthetic:
        for frames, blocks, stops, seed in QUICK_DRIVES if quick else DRIVES:
            name = f"drive {frames} f{' stops' if stops else ''} s{seed}"
            out.append((name, oracle.city_drive(frames, seed, blocks=blocks, stop_prob=stops)))
    return out


def ablate(gt_files: list[str], synthetic: bool = True, quick: bool = False, seeds=(0, 1)) -> list[dict]:
    """Gains (ATE without loops / with) of every method of ``METHODS`` on every sequence and seed."""
    runs = []
    for name, gt in _sequences(gt_files, synthetic, quick):
        for seed in seeds:
            case = oracle.oracle_case(gt, seed, 0.3)
            if len(case.true) < 2:
                print(f"{name} seed {seed}: fewer than 2 revisit loops, left out")
                continue
            tenth = case.wrong[: math.ceil(0.1 * len(case.true))]
            chain = ate(case.gt, build_graph(case.windows, [], False).optimize())
            runs.append((f"{name} s{seed}", case, tenth, chain))
    rows = []
    for method, options in METHODS.items():
        gains, mixed, wrong10, wrong30, true_kept, solve = [], [], 0, 0, [], []
        for label, case, tenth, chain in runs:
            graph = build_graph(case.windows, case.true, False, **options)
            poses, seconds = timed(graph.optimize)
            gains.append(chain / ate(case.gt, poses))
            true_kept.append(sum(bool(lp.accepted) for lp in graph.loops) / len(case.true))
            solve.append(seconds)
            graph = build_graph(case.windows, case.true + tenth, False, **options)
            mixed.append(chain / ate(case.gt, graph.optimize()))
            wrong10 += sum(bool(lp.accepted) for lp in graph.loops[len(case.true) :])
            if not options:
                graph = build_graph(case.windows, case.true + case.wrong, False, **options)
                graph.optimize()
                wrong30 += sum(bool(lp.accepted) for lp in graph.loops[len(case.true) :])
                print(f"  {label}: clean {gains[-1]:.1f}x, 10 % wrong {mixed[-1]:.1f}x", flush=True)
        log = torch.tensor(gains).log()
        rows.append(
            {
                "method": method,
                "gain_geomean": float(log.mean().exp()),
                "gain_min": min(gains),
                "below_3x": sum(g < 3 for g in gains),
                "gain_10pc_geomean": float(torch.tensor(mixed).log().mean().exp()),
                "gain_10pc_min": min(mixed),
                "true_kept": float(torch.tensor(true_kept).mean()),
                "wrong_kept_10pc": wrong10,
                "wrong_kept_30pc": wrong30 if not options else "",
                "solve_s_median": float(torch.tensor(solve).median()),
            }
        )
        print(
            f"{method}: {rows[-1]['gain_geomean']:.2f}x geomean, min {rows[-1]['gain_min']:.2f}x", flush=True
        )
    print(f"{len(runs)} runs: " + ", ".join(label for label, *_ in runs))
    return rows


class _PyposeGraph(torch.nn.Module):
    def __init__(self, X0, a, b, Z):
        import pypose as pp

        super().__init__()
        self.first = pp.from_matrix(X0[0], ltype=pp.Sim3_type)
        self.nodes = pp.Parameter(pp.from_matrix(torch.stack(X0[1:]), ltype=pp.Sim3_type, check=False))
        self.a, self.b = a, b
        self.Zinv = pp.from_matrix(torch.stack(Z), ltype=pp.Sim3_type, check=False).Inv()

    def forward(self, input=None):
        import pypose as pp

        X = pp.LieTensor(torch.cat([self.first[None], self.nodes], 0), ltype=pp.Sim3_type)
        return (self.Zinv @ X[self.a].Inv() @ X[self.b]).Log().tensor()


def pypose_solve(X0, odometry, loops, *, max_iterations=30, **_):
    """The Gaussian solve of ``gpa_adapt.inference.graph_solver`` with pypose's LM (dense, from ``X0``)."""
    import pypose as pp

    edges = odometry + loops
    # pypose's sim3 tangent is (translation, rotation, scale); gtsam's (rotation, translation, scale)
    sig = torch.stack([torch.cat([e.sigmas[3:6], e.sigmas[0:3], e.sigmas[6:]]) for e in edges])
    model = _PyposeGraph(X0, torch.tensor([e.a for e in edges]), torch.tensor([e.b for e in edges]),
                         [e.Z for e in edges])  # fmt: skip
    lm = pp.optim.LM(model, weight=torch.diag_embed(1 / sig**2))
    last = None
    for _ in range(max_iterations):
        loss = float(lm.step(input=None))
        if last is not None and last - loss <= 1e-6 * last:
            break
        last = loss
    X = torch.cat([model.first[None], model.nodes.detach()], 0)
    return [pp.LieTensor(x, ltype=pp.Sim3_type).matrix() for x in X], 1.0, 1.0


def backends(seed: int = 0) -> list[dict]:
    import gpa_adapt.inference.graph_closure as closure

    if not oracle.KITTI_09.is_file():
        print(f"KITTI 09 GT not found at {oracle.KITTI_09}: backend comparison skipped")
        return []
    case = oracle.oracle_case(oracle.read_poses(oracle.KITTI_09), seed, 0.1)
    rows = []
    gtsam_solve = closure.solve_graph
    for name, solve in (("gtsam", gtsam_solve), ("pypose", pypose_solve)):
        closure.solve_graph = solve
        try:
            for label, loops in (("true loops", case.true), ("true + 10 % wrong", case.true + case.wrong)):
                graph = build_graph(case.windows, loops, depth=False, init="chain")
                poses, seconds = timed(graph.optimize)
                label = f"KITTI 09 seed {seed}, {label}"
                rows.append(
                    {"backend": name, "case": label, "ate_m": ate(case.gt, poses), "solve_s": seconds}
                )
        finally:
            closure.solve_graph = gtsam_solve
    plain = build_graph(case.windows, [], depth=False).optimize()
    rows.append(
        {"backend": "-", "case": f"KITTI 09 seed {seed}, no loops (chain)", "ate_m": ate(case.gt, plain)}
    )
    return rows


def print_rows(rows: list[dict]) -> None:
    keys = list(dict.fromkeys(k for r in rows for k in r))
    cells = [
        [f"{r[k]:.3f}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k in keys] for r in rows
    ]
    widths = [max(len(k), *(len(c[n]) for c in cells)) for n, k in enumerate(keys)]
    print("  ".join(k.ljust(w) for k, w in zip(keys, widths)))
    for c in cells:
        print("  ".join(v.ljust(w) for v, w in zip(c, widths)))


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="1,200 frames; with --ablate: five sequences")
    parser.add_argument("--frames", type=int, default=None)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--ablate", action="store_true", help="the accuracy ablation instead of timing")
    parser.add_argument("--gt", action="append", default=[], help="KITTI-format GT file for --ablate")
    parser.add_argument("--no-synthetic", action="store_true", help="--ablate on KITTI GT only")
    parser.add_argument("--backends", action="store_true", help="also gtsam vs pypose on KITTI 09")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", category=RuntimeWarning, module="gpa_adapt")
    if args.ablate:
        rows = ablate(args.gt, synthetic=not args.no_synthetic, quick=args.quick)
    else:
        rows = large_graph(args.frames or (1200 if args.quick else 4000))
    print_rows(rows)
    if args.backends:
        extra = backends()
        if extra:
            print_rows(extra)
        rows += extra
    return rows


if __name__ == "__main__":
    main()
