"""Render a seeded street sequence with exact ground truth: :func:`render_sequence`.

Frame ``i`` is rendered by casting one ray per pixel against all boxes at once and against the road
surface (a plane, or on routes with hills a height field searched up to twice ``max_range``),
shading the nearest hit with its material's procedural pattern, applying the per-frame illumination
and, for snow, splatting falling flakes. Depth is the metric z-depth of the visible surface (flakes
included), 0 for sky. The road's shape and the drive come from the route
(:mod:`gpa_adapt.synth.routes`); the intrinsics are KITTI's resized to the frame, then scaled and
shifted by the knobs ``focal_scale``, ``principal_dx`` and ``principal_dy``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from gpa_adapt.errors import ConfigError
from gpa_adapt.geometry.intrinsics import resize_intrinsics
from gpa_adapt.synth.presets import SynthKnobs, resolve_knobs
from gpa_adapt.synth.raycast import (
    RoadFrame,
    camera_rays,
    intersect_boxes,
    intersect_road,
)
from gpa_adapt.synth.routes import check_route, plan_route
from gpa_adapt.synth.scene import Boxes, Material, World
from gpa_adapt.synth.sequence import SynthSequence
from gpa_adapt.synth.shading import Surface, shade_surfaces, sky_colour
from gpa_adapt.synth.snow import Flakes, make_flakes, splat_flakes
from gpa_adapt.synth.terrain import intersect_terrain
from gpa_adapt.synth.world import build_world, repeat_textures
from gpa_adapt.threads import single_threaded

__all__ = ["KITTI_K", "KITTI_SIZE", "build_scene", "intrinsics_for", "render_frame", "render_sequence"]

KITTI_SIZE = (375, 1242)
"""(H, W) of KITTI odometry colour images (sequence 03)."""

KITTI_K = torch.tensor(
    [[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]], dtype=torch.float64
)
"""Colour-camera intrinsics of KITTI 2011_09_26 (principal point off-centre, as in the real camera)."""

_ANTIALIAS = 1.6
"""Texture filter width in pixels: detail is smoothed over this many pixels so that resampled views agree."""

_GROUND_SEEDS = {Material.ROAD: 101, Material.SIDEWALK: 202, Material.GRASS: 303, Material.KERB: 404}


def intrinsics_for(
    size: tuple[int, int], focal_scale: float = 1.0, principal_dx: float = 0.0, principal_dy: float = 0.0
) -> Tensor:
    """KITTI's colour intrinsics resized to ``size`` = (H, W), float64 (3, 3); then fx, fy times
    ``focal_scale`` and cx, cy shifted by ``principal_dx * W``, ``principal_dy * H`` pixels."""
    K = resize_intrinsics(KITTI_K, KITTI_SIZE, size)
    if (focal_scale, principal_dx, principal_dy) != (1.0, 0.0, 0.0):
        K = K.clone()
        K[0, 0] *= focal_scale
        K[1, 1] *= focal_scale
        K[0, 2] += principal_dx * size[1]
        K[1, 2] += principal_dy * size[0]
    return K


def _face_normals(axis: Tensor, sign: Tensor, yaw: Tensor) -> Tensor:
    """Road-frame normals ``(F, 3)`` of box faces given the face axis, side and box yaw."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    zero = torch.zeros_like(c)
    right = torch.stack([c, zero, -s], dim=-1)
    down = torch.stack([zero, torch.ones_like(c), zero], dim=-1)
    forward = torch.stack([s, zero, c], dim=-1)
    basis = torch.stack([right, down, forward], dim=1)  # (F, 3 axes, 3)
    return basis[torch.arange(axis.shape[0]), axis] * sign[:, None]


def _footprint(depth: Tensor, directions: Tensor, normal: Tensor, focal: float) -> Tensor:
    """Metres per pixel on the surface, widened at grazing angles (drives texture band-limiting)."""
    length = directions.norm(dim=-1)
    cosine = ((directions * normal).sum(-1).abs() / length).clamp_min(0.08)
    return _ANTIALIAS * depth * length / focal / cosine.pow(0.6)


def _box_surface(boxes: Boxes, hits, chosen: Tensor, origin: Tensor, dirs: Tensor, focal: float) -> Surface:
    idx = hits.index[chosen]
    local, axis, sign = hits.local[chosen], hits.axis[chosen], hits.sign[chosen]
    half = boxes.half[idx]
    height = half[:, 1] - local[:, 1]
    u = torch.where(axis == 0, local[:, 2], local[:, 0])
    v = torch.where(axis == 1, local[:, 2], height)
    normal = _face_normals(axis, sign, boxes.yaw[idx])
    t = hits.t[chosen]
    point = origin + t[:, None] * dirs
    zeros = torch.zeros_like(t)
    return Surface(
        material=boxes.material[idx],
        u=u,
        v=v,
        x=point[:, 0],
        z=point[:, 2],
        s=zeros,
        lateral=zeros,
        footprint=_footprint(t, dirs, normal, focal),
        seed=boxes.seed[idx] + 7 * axis + (sign > 0).long(),
        color_a=boxes.color_a[idx],
        color_b=boxes.color_b[idx],
        axis=axis,
        normal=normal,
    )


def _road_surface(world: World, road, chosen: Tensor, dirs: Tensor, focal: float) -> Surface:
    layout = world.layout
    lateral, s, kerb = road.lateral[chosen], road.s[chosen], road.kerb[chosen]
    on_road = (lateral >= layout.road_left) & (lateral <= layout.road_right)
    far_out = (lateral > layout.road_right + layout.sidewalk_width) | (
        lateral < layout.road_left - layout.sidewalk_width
    )
    material = torch.full_like(s, int(Material.SIDEWALK), dtype=torch.int64)
    material[on_road] = int(Material.ROAD)
    material[far_out] = int(Material.GRASS)
    material[kerb] = int(Material.KERB)
    normal = torch.tensor([0.0, -1.0, 0.0]).expand(s.shape[0], 3).clone()
    if world.path.elevation is not None:
        # The road surface tilts with the grade: up = (-grade * forward, 1) normalised (y down).
        s_np = s.numpy()
        _, heading = world.path.at(s_np)
        grade = world.path.grade(s_np)
        tilt = torch.as_tensor(
            np.stack([-grade * np.sin(heading), -np.ones_like(grade), -grade * np.cos(heading)], -1)
        )
        normal = torch.nn.functional.normalize(tilt.to(torch.float32), dim=-1)
    if kerb.any():
        _, heading = world.path.at(s[kerb].numpy())
        heading = torch.as_tensor(heading, dtype=torch.float32)
        side = road.kerb_side[chosen][kerb]
        normal[kerb] = -side[:, None] * torch.stack(
            [torch.cos(heading), torch.zeros_like(heading), -torch.sin(heading)], dim=-1
        )
    seeds = torch.tensor([_GROUND_SEEDS.get(Material(m), 0) for m in range(len(Material))])
    point = road.point[chosen]
    t = road.t[chosen]
    if world.path.elevation is None:
        height = world.ground_y - point[:, 1]
    else:
        height = torch.as_tensor(world.ground_at(s.numpy()), dtype=torch.float32) - point[:, 1]
    return Surface(
        material=material,
        u=s,
        v=height,
        x=point[:, 0],
        z=point[:, 2],
        s=s,
        lateral=lateral,
        footprint=_footprint(t, dirs, normal, focal),
        seed=seeds[material] + 1000 * world.seed,
        color_a=torch.zeros(s.shape[0], 3),
        color_b=torch.zeros(s.shape[0], 3),
        axis=torch.full_like(material, -1),
        normal=normal,
    )


def render_frame(
    world: World,
    road: RoadFrame,
    pose_c2w: np.ndarray,
    rays: Tensor,
    size: tuple[int, int],
    focal: float,
    time: float,
    knobs: SynthKnobs,
    progress: float,
    flakes: Flakes | None,
    K: Tensor,
) -> tuple[Tensor, Tensor, Tensor]:
    """One frame in the road frame: RGB ``(3, H, W)``, z-depth ``(H, W)`` (0 = sky), dynamic mask ``(H, W)``.

    ``progress`` in [0, 1] is the position in the sequence (drives the illumination change).
    """
    H, W = size
    rotation = torch.as_tensor(pose_c2w[:3, :3], dtype=torch.float32)
    origin = torch.as_tensor(pose_c2w[:3, 3], dtype=torch.float32)
    dirs = rays @ rotation.T
    boxes = world.boxes_at(time)
    radius = boxes.half.norm(dim=-1)
    offset = boxes.center - origin
    forward = rotation[:, 2]
    keep = (offset.norm(dim=-1) - radius < knobs.max_range) & (offset @ forward > -radius)
    boxes = boxes.select(keep)
    box_hits = intersect_boxes(origin, dirs, boxes, rotation, K, size)
    if road.has_elevation:
        road_hits = intersect_terrain(
            origin, dirs, road, world.layout, world.ground_y, limit=box_hits.t, max_depth=2 * knobs.max_range
        )
    else:
        road_hits = intersect_road(origin, dirs, road, world.layout, world.ground_y, limit=box_hits.t)
    box_first = box_hits.t <= road_hits.t
    depth = torch.where(box_first, box_hits.t, road_hits.t)
    sky = ~torch.isfinite(depth)
    colour = torch.zeros(H * W, 3)
    on_box = box_first & ~sky
    on_road = ~box_first & ~sky
    if on_box.any():
        surface = _box_surface(boxes, box_hits, on_box, origin, dirs[on_box], focal)
        colour[on_box] = shade_surfaces(surface, world.layout, knobs.snow_ground, knobs.ambient)
    if on_road.any():
        surface = _road_surface(world, road_hits, on_road, dirs[on_road], focal)
        colour[on_road] = shade_surfaces(surface, world.layout, knobs.snow_ground, knobs.ambient)
    if sky.any():
        colour[sky] = sky_colour(
            dirs[sky], knobs.overcast, torch.tensor(knobs.sky_horizon), torch.tensor(knobs.sky_zenith)
        )
    depth = torch.where(sky, torch.zeros_like(depth), depth)
    dynamic = torch.zeros(H * W, dtype=torch.bool)
    dynamic[on_box] = boxes.agent[box_hits.index[on_box]] >= 0
    colour, depth, dynamic = colour.reshape(H, W, 3), depth.reshape(H, W), dynamic.reshape(H, W)
    if flakes is not None:
        colour, depth, flake_mask = splat_flakes(flakes, time, pose_c2w, K, colour, depth, world.ground_y)
        dynamic = dynamic | flake_mask
    gain = knobs.illumination_start + (knobs.illumination_end - knobs.illumination_start) * progress
    tint = 1.0 + (torch.tensor(knobs.tint_end) - 1.0) * progress
    colour = colour * (gain * tint)
    colour = 0.5 + (colour - 0.5) * knobs.contrast
    return colour.clamp(0.0, 1.0).permute(2, 0, 1).contiguous(), depth, dynamic


def _seed_streams(seed: int) -> list[np.random.Generator]:
    """Independent generators for path, drive, static world, agents, flakes and terrain (elevation,
    bumps); the first five are the same as before the terrain stream existed."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(6)]


def build_scene(frames: int, seed: int, knobs: SynthKnobs, route: str = "mixed") -> tuple[World, np.ndarray]:
    """The world and the road-frame camera-to-world poses ``(N, 4, 4)`` float64 of the ego camera."""
    rng_path, rng_drive, rng_static, rng_agents, rng_flakes, rng_terrain = _seed_streams(seed)
    plan = plan_route(route, frames, knobs, rng_path, rng_drive, rng_terrain)
    path, drive = plan.path, plan.drive
    travel = float(drive.s[-1])
    if path.period is not None:
        s_range, flake_range = (0.0, path.period), (0.0, path.period)
    else:
        s_range, flake_range = (-30.0, travel + min(knobs.max_range, 120.0)), (-5.0, travel + 45.0)
    world = build_world(
        path,
        drive,
        rng_static,
        rng_agents,
        camera_height=knobs.camera_height,
        s_range=s_range,
        building_density=knobs.building_density,
        clutter_density=knobs.clutter_density,
        parked_cars=knobs.parked_cars,
        vehicles=knobs.vehicles,
        pedestrians=knobs.pedestrians,
        snow_ground=knobs.snow_ground,
    )
    world.seed = seed % 1000
    world.extras["route"] = route
    if knobs.repeat_textures:
        repeat_textures(world)
    if knobs.flakes > 0:
        world.extras["flakes"] = make_flakes(path, flake_range, knobs.flakes, knobs.camera_height, rng_flakes)
    return world, plan.poses


def render_sequence(
    preset: str = "clear",
    frames: int = 40,
    size: tuple[int, int] = (128, 416),
    seed: int = 0,
    route: str = "mixed",
    **knobs: Any,
) -> SynthSequence:
    """Render a seeded synthetic driving sequence with exact ground truth.

    Args:
        preset: ``"clear" | "urban" | "snow" | "dusk"`` (see :data:`~gpa_adapt.synth.presets.PRESETS`).
        frames: number of frames N (>= 1), spaced ``1 / fps`` seconds.
        size: ``(H, W)`` in pixels; intrinsics are KITTI's resized to it (then the K knobs).
        seed: seeds the road, drive, buildings, agents and flakes (same seed -> identical output).
        route: ``"mixed" | "straight" | "curves" | "junctions" | "hills" | "loop"`` (see
            :mod:`gpa_adapt.synth.routes`); ``mixed`` is the original random street.
        **knobs: any :class:`~gpa_adapt.synth.presets.SynthKnobs` field, overriding the preset.

    Returns:
        A :class:`~gpa_adapt.synth.sequence.SynthSequence` (images ``(N, 3, H, W)`` in [0, 1], depth,
        dynamic mask, camera-to-world float64 poses with ``poses[0] = I``, K, timestamps).
    """
    resolved = resolve_knobs(preset, knobs)
    check_route(route)
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise ConfigError(f"render_sequence frames={frames!r}: expected a positive integer")
    if (
        not isinstance(size, list | tuple)
        or len(size) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 8 for v in size)
    ):
        raise ConfigError(f"render_sequence size={size!r}: expected (H, W), two integers >= 8")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ConfigError(f"render_sequence seed={seed!r}: expected an integer")
    with single_threaded():
        return _render(preset, frames, (int(size[0]), int(size[1])), seed, resolved, route)


def _render(
    preset: str, frames: int, size: tuple[int, int], seed: int, resolved: SynthKnobs, route: str
) -> SynthSequence:
    height, width = size
    world, road_poses = build_scene(frames, seed, resolved, route)
    K64 = intrinsics_for((height, width), resolved.focal_scale, resolved.principal_dx, resolved.principal_dy)
    K = K64.to(torch.float32)
    rays = camera_rays(K, height, width)
    road = RoadFrame(world.path)
    focal = float(0.5 * (K[0, 0] + K[1, 1]))
    flakes = world.extras.get("flakes")
    images = torch.empty(frames, 3, height, width)
    depth = torch.empty(frames, height, width)
    dynamic = torch.empty(frames, height, width, dtype=torch.bool)
    times = world.drive.times
    for i in range(frames):
        progress = i / (frames - 1) if frames > 1 else 0.0
        images[i], depth[i], dynamic[i] = render_frame(
            world,
            road,
            road_poses[i],
            rays,
            (height, width),
            focal,
            float(times[i]),
            resolved,
            progress,
            flakes,
            K,
        )
    poses = np.linalg.inv(road_poses[0])[None] @ road_poses
    return SynthSequence(
        images=images,
        depth=depth,
        dynamic_mask=dynamic,
        poses=torch.as_tensor(poses, dtype=torch.float64),
        K=K,
        timestamps=torch.arange(frames, dtype=torch.float64) / resolved.fps,
        name=f"synth-{preset}-seed{seed}" if route == "mixed" else f"synth-{preset}-{route}-seed{seed}",
        preset=preset,
        seed=seed,
        knobs=resolved,
        route=route,
    )
