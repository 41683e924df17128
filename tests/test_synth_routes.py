"""Routes of the synthetic street renderer (gpa_adapt.synth.routes) and the pre-training knobs.

Geometry is checked on the ground-truth poses; images on independent numpy warps with the GT depth,
poses and K (tests/numpy_warp.py via ``warp_errors`` of test_synth.py).
"""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
import torch

from gpa_adapt.data import open_sequence
from gpa_adapt.errors import ConfigError
from gpa_adapt.synth import intrinsics_for, render_sequence
from gpa_adapt.synth.presets import resolve_knobs
from gpa_adapt.synth.raycast import RoadFrame, camera_rays
from gpa_adapt.synth.render import build_scene
from gpa_adapt.synth.routes import ROUTES, plan_route, speed_limit
from gpa_adapt.synth.scene import Material
from gpa_adapt.synth.terrain import intersect_terrain
from test_synth import warp_errors

TINY = (16, 52)
SMALL = (48, 160)

# Fingerprints of the renderer before routes existed (commit 08a3a01, torch 2.13 CPU) for
# (preset, frames, size, seed, knobs): sha256 of the float64 poses, K and timestamps rounded to 1e-9,
# and image / depth statistics, compared to float tolerance because the float32 shading and
# ray casting round differently on other CPUs (a raw sha256 of the images was machine-dependent).
MIXED_CHECKSUMS = [
    (
        "clear",
        8,
        (48, 160),
        0,
        {},
        (
            "96d14cfe0b7a4569a382631b229375bd0c8855141256244d6f5f2ca30916de44",
            0.295877,
            0.134663,
            21.12278,
            21.639799,
            0,
        ),
    ),
    (
        "urban",
        6,
        (48, 160),
        2,
        {},
        (
            "b1eb5d05d8863e828f95816f4a50ea9059b17f6f84d3a5e7ad3901882275a63f",
            0.323179,
            0.146342,
            18.509609,
            18.107572,
            1573,
        ),
    ),
    (
        "snow",
        5,
        (48, 160),
        1,
        {},
        (
            "fa829e2c2faa0b6189dcc3e4967154154a0678cf2a49ee3f397c0f7a3e9df8d7",
            0.554103,
            0.159332,
            18.985576,
            20.340046,
            1761,
        ),
    ),
    (
        "dusk",
        4,
        (40, 128),
        3,
        {"turns": False, "curviness": 2.0},
        (
            "1bd2d51a6305246bb0a331c6b2f5e4ea14fe4332f28134b5e359444ea51ca24e",
            0.188824,
            0.130454,
            23.814022,
            262.445888,
            0,
        ),
    ),
    (
        "clear",
        40,
        (56, 168),
        0,
        {},
        (
            "be5e57aca706ec26228fe932bb9cd75abe4e00f257413deba0a29c2bcfabe489",
            0.290506,
            0.131493,
            20.784322,
            20.52751,
            0,
        ),
    ),
]


def digest(seq) -> str:
    h = hashlib.sha256()
    for name in ("images", "depth", "dynamic_mask", "poses", "K", "timestamps"):
        h.update(getattr(seq, name).contiguous().numpy().tobytes())
    return h.hexdigest()


def fingerprint(seq) -> tuple:
    """Poses, K, timestamps sha256 (to 1e-9); image mean and std; valid-depth mean and std; mask count."""
    h = hashlib.sha256()
    for name in ("poses", "K", "timestamps"):  # rounded: libm's last bit may differ between CPUs
        h.update(np.round(getattr(seq, name).double().numpy(), 9).tobytes())
    images = seq.images.double()
    depth = seq.depth.double()[seq.depth > 0]
    stats = (images.mean(), images.std(), depth.mean(), depth.std())
    return (h.hexdigest(), *(round(float(v), 6) for v in stats), int(seq.dynamic_mask.sum()))


def headings(poses: torch.Tensor) -> np.ndarray:
    """Unwrapped heading (yaw about the first camera's y axis) of every camera, radians."""
    forward = poses[:, :3, 2].numpy()
    return np.unwrap(np.arctan2(forward[:, 0], forward[:, 2]))


def speeds(poses: torch.Tensor, fps: float = 10.0) -> np.ndarray:
    return (poses[1:, :3, 3] - poses[:-1, :3, 3]).norm(dim=-1).numpy() * fps


def gt_poses(route: str, frames: int, seed: int = 0, **knobs) -> torch.Tensor:
    """The GT camera-to-world poses ``(N, 4, 4)`` a render would return (world = first camera),
    from the scene alone (no pixels rendered); test_rendered_poses_are_the_scene_poses checks this."""
    _, poses = build_scene(frames, seed, resolve_knobs("clear", knobs), route)
    return torch.as_tensor(np.linalg.inv(poses[0])[None] @ poses)


LOOP60 = {"fps": 2.5, "stops": 0}


@pytest.fixture(scope="module")
def routes60():
    """GT poses of every route's default 60-frame drive (the loop, which needs longer, at 2.5 fps)."""
    return {route: gt_poses(route, 60, **(LOOP60 if route == "loop" else {})) for route in ROUTES}


@pytest.mark.parametrize("route", ROUTES)
def test_rendered_poses_are_the_scene_poses(route):
    knobs = {"fps": 0.5, "stops": 0} if route == "loop" else {}
    seq = render_sequence("clear", frames=12, size=(8, 8), seed=0, route=route, **knobs)
    assert seq.route == route
    torch.testing.assert_close(seq.poses, gt_poses(route, 12, **knobs), rtol=0, atol=1e-12)


@pytest.mark.parametrize("case", MIXED_CHECKSUMS, ids=lambda c: f"{c[0]}-{c[1]}x{c[2][0]}")
def test_mixed_route_reproduces_the_renderer_before_routes(case):
    preset, frames, size, seed, knobs, expected = case
    seq = render_sequence(preset, frames=frames, size=size, seed=seed, **knobs)
    found = fingerprint(seq)
    assert found[0] == expected[0]  # poses, K and timestamps
    assert found[1:5] == pytest.approx(expected[1:5], rel=2e-5, abs=2e-6)
    assert abs(found[5] - expected[5]) <= 2 + 0.005 * seq.dynamic_mask.numel()
    assert seq.route == "mixed" and seq.name == f"synth-{preset}-seed{seed}"


def test_explicit_mixed_route_equals_the_default():
    a = render_sequence("urban", frames=4, size=(32, 104), seed=5)
    b = render_sequence("urban", frames=4, size=(32, 104), seed=5, route="mixed", grade=0.0, bumps=0.0)
    assert digest(a) == digest(b)


def test_straight_route_has_no_yaw(routes60):
    poses = routes60["straight"]
    R = poses[:, :3, :3]
    # Only pitch (braking) changes: the camera x axis never leaves the first camera's x axis.
    torch.testing.assert_close(R[:, :, 0], torch.tensor([1.0, 0, 0], dtype=torch.float64).expand(60, 3))
    assert float(poses[:, 0, 3].abs().max()) < 1e-12
    assert float(np.abs(headings(poses)).max()) < 1e-12
    assert float(poses[-1, 2, 3]) > 15.0


def test_curves_turn_both_ways_over_sixty_degrees(routes60):
    for seed in (0, 1, 2, 3):
        poses = routes60["curves"] if seed == 0 else gt_poses("curves", 60, seed)
        rate = np.degrees(np.diff(headings(poses)))
        assert np.abs(rate).sum() > 70.0, (seed, np.abs(rate).sum())
        assert rate.max() > 1.0 and rate.min() < -1.0, seed
        # Curves, never a 90-degree turn in one go: the heading stays within +-75 degrees.
        assert np.abs(np.degrees(headings(poses))).max() < 75.0


def test_junctions_turn_ninety_degrees_slowing_down(routes60):
    poses = routes60["junctions"]
    heading = np.degrees(headings(poses))
    assert 80.0 < abs(heading[-1] - heading[0]) < 95.0
    speed = speeds(poses)
    rate = np.abs(np.diff(heading))
    apex = int(rate.argmax())
    before = speed[:apex].max()
    assert speed[apex] < 0.8 * before, (speed[apex], before)
    # A longer drive: a staircase of left and right turns, each about 90 degrees.
    _, poses = build_scene(300, 0, resolve_knobs("clear", {}), "junctions")
    yaw = np.degrees(np.unwrap(np.arctan2(poses[:, 0, 2], poses[:, 2, 2])))
    levels = np.round(yaw / 90.0)
    assert set(levels.tolist()) >= {0.0, 1.0} or set(levels.tolist()) >= {0.0, -1.0}
    assert np.abs(yaw - 90.0 * levels).min() < 2.0
    turns = np.diff(levels[np.abs(yaw - 90.0 * levels) < 5.0])
    assert (turns > 0).any() and (turns < 0).any(), "expected left and right turns"


def test_every_route_changes_speed_and_stops(routes60):
    for route, poses in routes60.items():
        speed = speeds(poses, LOOP60["fps"] if route == "loop" else 10.0)
        assert speed.max() - speed.min() > 1.5, route
        assert np.isfinite(speed).all() and speed.max() < 25.0
        if route != "loop":  # the loop's drive has stops=0
            still = np.nonzero(speed == 0.0)[0]
            assert len(still) >= 3, route
            for i in still:
                assert torch.equal(poses[i], poses[i + 1]), route


def test_speed_change_knob_strengthens_speed_changes():
    def spread(strength: float) -> float:
        _, poses = build_scene(
            200, 3, resolve_knobs("clear", {"speed_change": strength, "stops": 0}), "straight"
        )
        return float(np.diff(poses[:, 2, 3]).std())

    assert spread(2.5) > 1.8 * spread(1.0) > 0.0
    assert spread(0.0) < 0.2 * spread(1.0)


def test_speed_limit_brakes_before_and_accelerates_after_a_turn():
    world, _ = build_scene(300, 0, resolve_knobs("clear", {}), "junctions")
    path = world.path
    limit = speed_limit(path)
    kappa = np.abs(path.curvature())
    apex = int(kappa.argmax())
    assert limit[apex] == pytest.approx(math.sqrt(2.0 / kappa[apex]), rel=1e-6)
    ds = path.s[1] - path.s[0]
    accel = np.diff(limit**2) / (2 * ds)
    assert accel.min() >= -1.5 - 1e-6 and accel.max() <= 1.2 + 1e-6
    assert limit[apex - 80] > limit[apex] + 1.0  # 20 m before the apex: faster, braking towards it


def road_frame_poses(route: str, frames: int, **knobs):
    world, poses = build_scene(frames, 0, resolve_knobs("clear", knobs), route)
    pitch = -np.arcsin(poses[:, 1, 2])
    roll = np.arcsin(np.clip(poses[:, 1, 0] / np.cos(pitch), -1, 1))
    return world, poses, pitch, roll


def test_hills_move_and_tilt_the_camera():
    world, poses, pitch, roll = road_frame_poses("hills", 60)
    height = -poses[:, 1, 3]
    assert height.max() - height.min() > 0.5
    assert np.degrees(pitch.max() - pitch.min()) > 1.5
    assert 0.1 < np.degrees(np.abs(roll).max()) < 1.2
    # Up to ~7 % grade over the whole route, exactly what the elevation profile says.
    grade = np.diff(world.path.elevation) / np.diff(world.path.s)
    assert 0.06 < np.abs(grade).max() <= 0.0701
    # Flat routes never roll or bounce.
    _, flat, _, flat_roll = road_frame_poses("curves", 60)
    assert np.abs(flat_roll).max() < 1e-12 and np.abs(flat[:, 1, 3]).max() == 0.0


@pytest.fixture(scope="module")
def hills():
    return render_sequence("clear", frames=14, size=SMALL, seed=0, route="hills", stops=0)


def test_hills_depth_lies_on_the_height_field(hills):
    """Road pixels back-projected with the GT depth/pose/K lie on the road surface of the world model."""
    world, road_poses = build_scene(14, 0, hills.knobs, "hills")
    road = RoadFrame(world.path)
    H = hills.size[0]
    K_inv = torch.linalg.inv(hills.K.double())
    cx = round(float(hills.K[0, 2]))
    columns = torch.arange(cx - 6, cx + 7)
    rows = torch.arange(H - 8, H)
    v, u = torch.meshgrid(rows, columns, indexing="ij")
    pixels = torch.stack([u.double(), v.double(), torch.ones_like(u, dtype=torch.float64)], -1).reshape(-1, 3)
    for i in (0, 7, 13):
        depth = hills.depth[i, v.reshape(-1), u.reshape(-1)].double()
        local = depth[:, None] * (pixels @ K_inv.T)
        pose = torch.as_tensor(road_poses[i])
        points = local @ pose[:3, :3].T + pose[:3, 3]
        s, lateral = road.coords(points[:, [0, 2]].float())
        assert float(lateral.abs().max()) < 1.75  # the ego lane
        surface = world.ground_y - road.height(s).double()
        assert float((points[:, 1] - surface).abs().max()) < 2e-3, i
    # The camera stays camera_height above the road centre (plus the bump bounce, <= 2 cm per degree).
    s_cam = world.drive.s
    gap = (world.ground_y - world.path.height(s_cam)) - road_poses[:, 1, 3]
    assert np.abs(gap - 1.65).max() <= 0.02 * 0.8 + 1e-9 and np.abs(gap - 1.65).max() > 1e-3


def test_hills_ground_truth_warp_explains_the_images_as_on_a_flat_road(hills):
    flat = render_sequence("clear", frames=14, size=SMALL, seed=0, route="straight", stops=0)
    for offset in (1, 3):
        for target in (2, 6, 9):
            warped, unwarped, count = warp_errors(hills, target, target + offset, "static")
            flat_warped, _, _ = warp_errors(flat, target, target + offset, "static")
            assert count > 0.3 * hills.depth[target].numel()
            assert warped <= 0.3 * unwarped, (target, offset, warped, unwarped)
            assert warped <= 1.3 * flat_warped + 1e-3, (target, offset, warped, flat_warped)


def test_height_field_search_finds_the_first_hit_over_hill_tops():
    """Near-horizon rays over an 8 % hilly road: the first surface crossing agrees with dense sampling
    (10 cm steps along each ray), none passes over a hill top it touches (which bigger marching steps
    do: with unbounded Newton steps some 15-20 % of these hits are lost)."""
    world, poses = build_scene(300, 1, resolve_knobs("clear", {"grade": 0.08}), "hills")
    road, layout = RoadFrame(world.path), world.layout
    K = intrinsics_for(SMALL).float()
    rays = camera_rays(K, *SMALL).reshape(*SMALL, 3)[14:22:2, ::5].reshape(-1, 3)
    samples = torch.arange(0.1, 150.0, 0.1)
    found, truth = [], []
    for i in (60, 120, 240):
        rotation = torch.as_tensor(poses[i][:3, :3], dtype=torch.float32)
        origin = torch.as_tensor(poses[i][:3, 3], dtype=torch.float32)
        directions = rays @ rotation.T
        found.append(intersect_terrain(origin, directions, road, layout, world.ground_y, max_depth=150.0).t)
        points = origin + samples[None, :, None] * directions[:, None, :]
        s, lateral = road.coords(points[..., [0, 2]].reshape(-1, 2))
        off_road = ((lateral < layout.road_left) | (lateral > layout.road_right)).float()
        surface = world.ground_y - road.height(s) - layout.kerb_height * off_road
        below = surface.reshape(len(directions), -1) < points[..., 1]
        first = samples[below.float().argmax(1)]
        truth.append(torch.where(below.any(1), first, torch.full_like(first, float("inf"))))
    found, truth = torch.cat(found), torch.cat(truth)
    hit = torch.isfinite(truth)
    assert hit.sum() > 80 and (~hit).sum() > 80
    assert torch.equal(torch.isfinite(found), hit)
    assert float((found[hit] - truth[hit]).abs().max()) < 0.25


def test_objects_stand_on_the_sloped_ground():
    """Boxes standing on the ground reach below the sloped road surface under all four footprint corners."""
    world, _ = build_scene(60, 0, resolve_knobs("clear", {}), "hills")
    road = RoadFrame(world.path)
    boxes = world.static
    standing = (boxes.material != int(Material.FOLIAGE)) & (boxes.material != int(Material.CAR))
    boxes = boxes.select(standing)
    c, s = torch.cos(boxes.yaw), torch.sin(boxes.yaw)
    right = torch.stack([c, -s], -1) * boxes.half[:, :1]
    forward = torch.stack([s, c], -1) * boxes.half[:, 2:]
    bottom = boxes.center[:, 1] + boxes.half[:, 1]
    centre = boxes.center[:, [0, 2]]
    for a in (-1.0, 1.0):
        for b in (-1.0, 1.0):
            arc, _ = road.coords(centre + a * right + b * forward)
            ground = world.ground_y - road.height(arc)
            assert float((bottom - ground).min()) > -0.01
    # ... and not much deeper than the drop of the road over their footprint (+ 5 cm).
    arc, _ = road.coords(centre)
    depth = bottom - (world.ground_y - road.height(arc))
    span = boxes.half[:, [0, 2]].norm(dim=-1)
    assert float((depth - 1.3 * 0.0701 * 2 * span - 0.05).max()) < 0.01
    assert float(depth.max()) > 0.2  # wide facades on a slope really are sunk in


def test_agents_on_hills_are_exactly_the_dynamic_mask():
    """Moving agents on a sloped road change the image (and depth) exactly on the dynamic mask."""
    size = (32, 104)
    urban = render_sequence("urban", frames=6, size=size, seed=2, route="hills")
    still = render_sequence("urban", frames=6, size=size, seed=2, route="hills", vehicles=0, pedestrians=0)
    assert urban.dynamic_mask.float().mean() > 0.01
    changed = ((urban.images - still.images).abs() > 1e-5).any(dim=1) | (
        (urban.depth - still.depth).abs() > 1e-4
    )
    assert torch.equal(changed, urban.dynamic_mask)
    torch.testing.assert_close(urban.poses, still.poses, rtol=0, atol=0)


def test_loop_elevation_and_bumps_are_periodic():
    knobs = resolve_knobs("clear", {"grade": 0.04, "bumps": 0.6})
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(0).spawn(3)]
    plan = plan_route("loop", 300, knobs, *rngs)
    period = plan.path.period
    s = np.linspace(0.0, period, 57)
    np.testing.assert_allclose(plan.path.height(s + period), plan.path.height(s), atol=1e-12)
    np.testing.assert_allclose(plan.path.height(np.array([0.0, period])), 0.0, atol=1e-9)
    assert np.abs(plan.path.grade(s)).max() > 0.03
    for now, later in zip(plan.bumps.at(s), plan.bumps.at(s + period), strict=True):
        np.testing.assert_allclose(now, later, atol=1e-9)


def test_loop_revisits_the_start_and_closes():
    knobs = resolve_knobs("clear", {})
    world, poses = build_scene(300, 0, knobs, "loop")
    path = world.path
    assert path.period is not None and path.period == round(path.period)
    # The circuit closes: same place and heading (mod 360 degrees) after one lap.
    np.testing.assert_allclose(path.xz[-1], path.xz[0], atol=1e-9)
    assert abs(abs(path.heading[-1] - path.heading[0]) - 2 * np.pi) < 1e-9
    laps = world.drive.s[-1] / path.period
    assert 1.05 < laps < 1.3
    # The last camera is within a metre of a first-lap camera, with nearly the same heading.
    position = poses[:, [0, 2], 3]
    first_lap = np.nonzero(world.drive.s < 0.5 * path.period)[0]
    distance = np.linalg.norm(position[first_lap] - position[-1], axis=1)
    i = first_lap[int(distance.argmin())]
    assert distance.min() < 1.0
    relative = poses[i, :3, :3].T @ poses[-1, :3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(relative) - 1) / 2, -1, 1))) < 5.0
    # One set of objects per place on the circuit: all of them within one lap of arc length.
    s, _ = RoadFrame(path).coords(world.static.center[:, [0, 2]])
    assert float(s.min()) >= -1.0 and float(s.max()) <= path.period + 1.0


def test_loop_second_lap_sees_the_first_laps_world():
    seq = render_sequence("clear", frames=40, size=SMALL, seed=0, route="loop", fps=2.5, speed=10.0, stops=0)
    position = seq.poses[:, :3, 3].numpy()
    last = len(seq) - 1
    distance = np.linalg.norm(position[: len(seq) // 2] - position[last], axis=1)
    i = int(distance.argmin())
    assert distance[i] < 1.0 and i < 10
    warped, unwarped, count = warp_errors(seq, last, i, "static")
    assert count > 0.3 * seq.depth[last].numel()
    assert warped <= 0.25 * unwarped and warped < 0.01, (warped, unwarped)


def test_loop_too_short_is_a_config_error():
    with pytest.raises(ConfigError, match="loop"):
        render_sequence("clear", frames=60, size=TINY, seed=0, route="loop")
    with pytest.raises(ConfigError, match="laps"):
        build_scene(120, 0, resolve_knobs("clear", {}), "loop")


def test_intrinsics_knobs_give_the_expected_exact_K():
    size = SMALL
    knobs = {"focal_scale": 1.4, "principal_dx": 0.06, "principal_dy": -0.05}
    seq = render_sequence("clear", frames=6, size=size, seed=2, route="straight", stops=0, **knobs)
    base = intrinsics_for(size)
    expected = base.clone()
    expected[0, 0] *= 1.4
    expected[1, 1] *= 1.4
    expected[0, 2] += 0.06 * size[1]
    expected[1, 2] -= 0.05 * size[0]
    torch.testing.assert_close(seq.K, expected.float(), rtol=0, atol=1e-5)
    assert abs(float(seq.K[0, 0] - base[0, 0])) > 10
    torch.testing.assert_close(intrinsics_for(size, **knobs), expected)
    # The images were rendered with that K: the GT warp explains them.
    for target in (1, 3):
        warped, unwarped, _ = warp_errors(seq, target, target + 1, "static")
        assert warped <= 0.3 * unwarped
    default = render_sequence("clear", frames=6, size=size, seed=2, route="straight", stops=0)
    warped_wrong_k = warp_errors_with_k(seq, 3, 4, default.K)
    assert warped_wrong_k > 1.5 * warp_errors(seq, 3, 4, "static")[0]


def warp_errors_with_k(seq, target: int, source: int, K: torch.Tensor) -> float:
    """Static-pixel warp error when a wrong K is assumed (a negative control for the K check)."""
    from numpy_warp import numpy_inverse_warp

    data = seq.to_numpy()
    T = np.linalg.inv(data["poses"][source]) @ data["poses"][target]
    warped, valid = numpy_inverse_warp(data["images"][source], data["depth"][target], K.double().numpy(), T)
    return float(np.abs(warped - data["images"][target]).mean(-1)[valid].mean())


def test_repeat_textures_share_textures_and_keep_the_geometry():
    plain = render_sequence("clear", frames=3, size=SMALL, seed=4, route="straight")
    repeated = render_sequence("clear", frames=3, size=SMALL, seed=4, route="straight", repeat_textures=True)
    assert torch.equal(plain.depth, repeated.depth) and torch.equal(plain.poses, repeated.poses)
    assert (plain.images - repeated.images).abs().mean() > 0.01
    world, _ = build_scene(3, 4, repeated.knobs, "straight")
    boxes = world.static
    for material in (Material.FACADE, Material.CRATE, Material.CAR):
        rows = boxes.material == int(material)
        assert rows.sum() > 2
        assert len(torch.unique(boxes.seed[rows])) == 1
        assert len(torch.unique(boxes.color_a[rows], dim=0)) == 1
    plain_world, _ = build_scene(3, 4, plain.knobs, "straight")
    facades = plain_world.static.material == int(Material.FACADE)
    assert len(torch.unique(plain_world.static.seed[facades])) > 5


def test_synth_spec_passes_the_route_through():
    seq = open_sequence("synth:clear?route=straight&frames=5&size=16x52&seed=1&stops=0")
    direct = render_sequence("clear", frames=5, size=(16, 52), seed=1, route="straight", stops=0)
    assert seq.route == "straight" and seq.name == "synth-clear-straight-seed1"
    assert digest(seq) == digest(direct)
    hilly = open_sequence("synth:snow?route=hills&grade=0.05&bumps=0.3&frames=3&size=16x52&focal_scale=1.2")
    assert hilly.route == "hills" and hilly.knobs.grade == 0.05 and hilly.knobs.focal_scale == 1.2
    with pytest.raises(ConfigError, match="unknown synth route 'ring'"):
        open_sequence("synth:clear?route=ring&frames=3&size=16x52")


def test_bad_route_and_knob_values_raise_config_errors():
    with pytest.raises(ConfigError, match="route"):
        render_sequence("clear", frames=2, size=TINY, route="circle")
    with pytest.raises(ConfigError, match="focal_scale"):
        render_sequence("clear", frames=2, size=TINY, focal_scale=0.0)
    with pytest.raises(ConfigError, match="principal_dx"):
        render_sequence("clear", frames=2, size=TINY, principal_dx=0.6)
    with pytest.raises(ConfigError, match="grade"):
        render_sequence("clear", frames=2, size=TINY, route="hills", grade=0.5)
    with pytest.raises(ConfigError, match="bumps"):
        render_sequence("clear", frames=2, size=TINY, bumps=-1.0)
