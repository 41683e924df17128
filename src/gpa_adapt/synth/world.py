"""The procedural street: static boxes placed along the road and moving agents, from seeded draws.

Everything is placed relative to the :class:`~gpa_adapt.synth.trajectory.RoadPath` (arc length ``s``,
lateral offset ``+`` = right of the ego lane centre). Static objects are oriented boxes (buildings,
crates, bins, poles, tree trunks and crowns, parked cars); moving agents (vehicles, pedestrians) are
groups of boxes whose pose is a function of time. Random draws for static and moving content come
from separate generators, so removing the agents leaves the static world unchanged.

Objects stand on the local road height ``ground_y - elevation(s)``; on a sloped road a box reaches
below the ground by the drop over its footprint (plus 5 cm), so no box floats. On a closed path
(``path.period``) the world covers one lap, ``s`` in ``[0, period)``, exactly once: every position on
the circuit has one set of objects, seen again on the next lap.

The scene's types (:class:`Material`, :class:`RoadLayout`, :class:`Boxes`, :class:`Agents`,
:class:`World`) live in :mod:`gpa_adapt.synth.scene`; this module only decides what goes where.
"""

from __future__ import annotations

import numpy as np
import torch

from gpa_adapt.synth.agents import CAR_TRIM, car_parts, jitter, make_agents
from gpa_adapt.synth.scene import Boxes, Material, RoadLayout, World
from gpa_adapt.synth.trajectory import Drive, RoadPath

__all__ = ["build_world", "repeat_textures"]


_FACADE_COLOURS = np.array(
    [
        [0.62, 0.32, 0.24],
        [0.78, 0.70, 0.55],
        [0.55, 0.55, 0.58],
        [0.85, 0.82, 0.74],
        [0.45, 0.52, 0.62],
        [0.76, 0.60, 0.30],
        [0.50, 0.36, 0.30],
        [0.70, 0.74, 0.70],
    ]
)


class _BoxList:
    """Accumulates box rows before conversion to tensors."""

    def __init__(self) -> None:
        self.rows: dict[str, list] = {k: [] for k in Boxes.__dataclass_fields__}

    def add(self, center, half, yaw, material, color_a, color_b, seed, agent=-1) -> None:
        for key, value in zip(
            Boxes.__dataclass_fields__, (center, half, yaw, int(material), color_a, color_b, seed, agent)
        ):
            self.rows[key].append(value)

    def to_boxes(self) -> Boxes:
        if not self.rows["center"]:
            empty = {
                "center": np.zeros((0, 3)),
                "half": np.zeros((0, 3)),
                "yaw": np.zeros(0),
                "material": np.zeros(0),
                "color_a": np.zeros((0, 3)),
                "color_b": np.zeros((0, 3)),
                "seed": np.zeros(0),
                "agent": np.zeros(0),
            }
            return Boxes.from_numpy(empty)
        return Boxes.from_numpy({k: np.asarray(v) for k, v in self.rows.items()})


def _ground(path: RoadPath, s: float, ground_y: float) -> float:
    """Road-frame y of the road surface at arc length ``s``."""
    return ground_y if path.elevation is None else ground_y - float(path.height(np.array(s)))


def _place(
    path: RoadPath,
    s: float,
    lateral: float,
    ground_y: float,
    height: float,
    yaw_extra: float = 0.0,
    extent: float = 0.0,
) -> tuple[np.ndarray, float, float]:
    """Centre, yaw and (grown) height of a box of ``height`` standing on the road at ``(s, lateral)``.

    On a sloped road the box is extended downwards by the largest drop of the road within ``extent``
    metres of arc length (its half diagonal, with slack for curves) plus 5 cm, so that it meets the
    ground everywhere.
    """
    xz = path.offset(np.array(s), np.array(lateral))
    _, heading = path.at(np.array(s))
    if path.elevation is None:
        return np.array([xz[0], ground_y - height / 2, xz[1]]), float(heading) + yaw_extra, height
    top = _ground(path, s, ground_y) - height
    bottom = ground_y - float(path.height(np.linspace(s - extent, s + extent, 9)).min()) + 0.05
    return np.array([xz[0], 0.5 * (top + bottom), xz[1]]), float(heading) + yaw_extra, bottom - top


def _road_clearance_ok(
    path: RoadPath, layout: RoadLayout, centers, halves, yaws, margin: float
) -> np.ndarray:
    """True for boxes whose footprint (grown by ``margin``) touches no point of the road surface."""
    if len(centers) == 0:
        return np.zeros(0, dtype=bool)
    s = path.s[::4]
    lateral = np.linspace(layout.road_left, layout.road_right, 9)
    points = path.offset(np.repeat(s, len(lateral)), np.tile(lateral, len(s)))
    centers, halves, yaws = np.asarray(centers), np.asarray(halves), np.asarray(yaws)
    d = points[None, :, :] - centers[:, None, [0, 2]]
    c, sn = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    local_x = c * d[..., 0] - sn * d[..., 1]
    local_z = sn * d[..., 0] + c * d[..., 1]
    inside = (np.abs(local_x) < halves[:, None, 0] + margin) & (np.abs(local_z) < halves[:, None, 2] + margin)
    return ~inside.any(axis=1)


def _add_parked_car(boxes: _BoxList, rng: np.random.Generator, center_ground: np.ndarray, yaw: float) -> None:
    """A static car whose footprint centre on the ground is ``center_ground`` (road frame)."""
    colour, parts = car_parts(rng)
    c, sn = np.cos(yaw), np.sin(yaw)
    for local, half in parts:
        offset = np.array([c * local[0] + sn * local[2], local[1], -sn * local[0] + c * local[2]])
        boxes.add(center_ground + offset, half, yaw, Material.CAR, colour, CAR_TRIM, rng.integers(1 << 30))


def build_world(
    path: RoadPath,
    drive: Drive,
    rng_static: np.random.Generator,
    rng_agents: np.random.Generator,
    *,
    camera_height: float,
    s_range: tuple[float, float],
    building_density: float,
    clutter_density: float,
    parked_cars: float,
    vehicles: int,
    pedestrians: int,
    snow_ground: bool,
) -> World:
    """Populate both sides of the road over arc lengths ``s_range`` (metres; one lap on a closed path).

    Densities scale the expected count per 100 m; ``vehicles``/``pedestrians`` are total agent counts.
    On a closed path the dashes repeat a whole number of times per lap and no object straddles the
    lap's seam.
    """
    layout = RoadLayout()
    closed = path.period is not None
    if closed:
        dash_period = path.period / max(1, round(path.period / layout.dash_period))
        layout = RoadLayout(dash_period=dash_period, dash_length=dash_period / 3)
    ground_y = camera_height
    s_lo, s_hi = s_range
    boxes = _BoxList()
    candidates = _BoxList()

    for side in (-1.0, 1.0):
        edge = layout.road_right if side > 0 else layout.road_left
        # Buildings: a row of facades behind the sidewalk, with occasional gaps.
        cursor = s_lo
        while cursor < s_hi and building_density > 0:
            width = rng_static.uniform(6.0, 18.0)
            gap = rng_static.uniform(2.0, 10.0) if rng_static.random() < 0.25 / building_density else 0.3
            depth, height = rng_static.uniform(6.0, 14.0), rng_static.uniform(5.0, 22.0)
            setback = rng_static.uniform(0.0, 3.0 / building_density)
            lateral = edge + side * (layout.sidewalk_width + setback + depth / 2)
            if closed and cursor + width > s_hi:
                break
            center, yaw, height = _place(
                path, cursor + width / 2, lateral, ground_y, height, extent=1.3 * np.hypot(width, depth) / 2
            )
            colour = jitter(rng_static, _FACADE_COLOURS[rng_static.integers(len(_FACADE_COLOURS))])
            accent = jitter(rng_static, np.array([0.15, 0.18, 0.22]) + rng_static.uniform(0, 0.25), 0.05)
            candidates.add(
                center,
                np.array([depth / 2, height / 2, width / 2]),
                yaw,
                Material.FACADE,
                colour,
                accent,
                rng_static.integers(1 << 30),
            )
            cursor += width + gap
        # Poles near the kerb, trees further in, clutter boxes on the sidewalk.
        for kind, spacing in (("pole", 18.0), ("tree", 14.0), ("crate", 9.0)):
            density = clutter_density
            cursor = s_lo + rng_static.uniform(0, spacing)
            while cursor < s_hi and density > 0:
                if kind == "pole":
                    height = rng_static.uniform(4.0, 7.0)
                    lateral = edge + side * 0.5
                    center, yaw, height = _place(path, cursor, lateral, ground_y, height, extent=0.1)
                    half = np.array([0.08, height / 2, 0.08])
                    candidates.add(
                        center,
                        half,
                        yaw,
                        Material.METAL,
                        jitter(rng_static, np.array([0.5, 0.5, 0.52])),
                        np.array([0.3, 0.3, 0.3]),
                        rng_static.integers(1 << 30),
                    )
                elif kind == "tree":
                    trunk = rng_static.uniform(2.0, 3.2)
                    lateral = edge + side * rng_static.uniform(1.6, 2.4)
                    center, yaw, grown = _place(path, cursor, lateral, ground_y, trunk, extent=0.2)
                    candidates.add(
                        center,
                        np.array([0.14, grown / 2, 0.14]),
                        yaw,
                        Material.BARK,
                        jitter(rng_static, np.array([0.36, 0.26, 0.18])),
                        np.array([0.2, 0.14, 0.1]),
                        rng_static.integers(1 << 30),
                    )
                    crown_w, crown_h = rng_static.uniform(1.2, 1.8), rng_static.uniform(1.5, 2.8)
                    crown = center.copy()
                    crown[1] = _ground(path, cursor, ground_y) - trunk - crown_h / 2 + 0.3
                    candidates.add(
                        crown,
                        np.array([crown_w, crown_h / 2, crown_w]),
                        yaw + rng_static.uniform(0, 1.5),
                        Material.FOLIAGE,
                        jitter(rng_static, np.array([0.22, 0.42, 0.16]), 0.08),
                        np.array([0.1, 0.22, 0.06]),
                        rng_static.integers(1 << 30),
                    )
                else:
                    size = rng_static.uniform(0.4, 1.6, size=3)
                    size[1] = rng_static.uniform(0.5, 1.5)
                    lateral = edge + side * rng_static.uniform(0.9, layout.sidewalk_width - 0.2)
                    center, yaw, size[1] = _place(
                        path, cursor, lateral, ground_y, size[1], rng_static.uniform(-0.6, 0.6), size.max()
                    )
                    base = rng_static.uniform(0.15, 0.85, size=3)
                    candidates.add(
                        center,
                        size / 2,
                        yaw,
                        Material.CRATE,
                        base,
                        jitter(rng_static, base * 0.5),
                        rng_static.integers(1 << 30),
                    )
                cursor += spacing / density * rng_static.uniform(0.6, 1.4)
    # Parked cars in the parking strip on the right, clear of the ego lane.
    cursor = s_lo + rng_static.uniform(0, 20.0)
    while parked_cars > 0 and cursor < s_hi - (5.0 if closed else 0.0):
        center, yaw, _ = _place(path, cursor, 0.5 * (1.75 + layout.road_right) + 0.25, ground_y, 0.0)
        center[1] = _ground(path, cursor, ground_y)
        _add_parked_car(boxes, rng_static, center, yaw)
        cursor += 100.0 / parked_cars * rng_static.uniform(0.5, 1.5)

    pending = candidates.to_boxes()
    ok = _road_clearance_ok(
        path, layout, pending.center.numpy()[:, :], pending.half.numpy(), pending.yaw.numpy(), 0.2
    )
    static = Boxes.cat([boxes.to_boxes(), pending.select(torch.as_tensor(ok))])
    agents = make_agents(path, drive, rng_agents, layout, vehicles, pedestrians, s_range)
    return World(
        path=path,
        drive=drive,
        layout=layout,
        static=static,
        agents=agents,
        ground_y=ground_y,
        snow_ground=snow_ground,
    )


def repeat_textures(world: World) -> None:
    """Give every static box and agent part of a material the texture seed and colours of that
    material's first box (in place): facades, crates, cars, ... all look alike, geometry is unchanged."""
    static = world.static
    for material in torch.unique(static.material).tolist():
        rows = torch.nonzero(static.material == material)[:, 0]
        first = int(rows[0])
        static.seed[rows] = static.seed[first].clone()
        static.color_a[rows] = static.color_a[first].clone()
        static.color_b[rows] = static.color_b[first].clone()
    agents = world.agents
    for material in np.unique(agents.part_material).tolist():
        rows = np.nonzero(agents.part_material == material)[0]
        first = rows[0]
        agents.part_seed[rows] = agents.part_seed[first].copy()
        agents.part_color_a[rows] = agents.part_color_a[first].copy()
        agents.part_color_b[rows] = agents.part_color_b[first].copy()
