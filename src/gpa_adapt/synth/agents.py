"""Moving agents of a synthetic street (oncoming platoon, a lead car, pedestrians) and the car model.

:func:`make_agents` draws the agents from their own generator, so removing them leaves the static
world of :func:`gpa_adapt.synth.world.build_world` unchanged; :func:`car_parts` is the one car shape,
shared with the parked cars there.
"""

from __future__ import annotations

import numpy as np

from gpa_adapt.synth.scene import Agents, Material, RoadLayout
from gpa_adapt.synth.trajectory import Drive, RoadPath

__all__ = ["CAR_TRIM", "car_parts", "jitter", "make_agents"]

_CAR_COLOURS = np.array(
    [
        [0.75, 0.1, 0.1],
        [0.1, 0.2, 0.6],
        [0.85, 0.85, 0.85],
        [0.12, 0.12, 0.13],
        [0.5, 0.52, 0.55],
        [0.2, 0.45, 0.25],
    ]
)


def jitter(rng: np.random.Generator, colour: np.ndarray, amount: float = 0.06) -> np.ndarray:
    """``colour`` (3,) with each channel moved by up to ``amount``, kept inside (0.02, 0.98)."""
    return np.clip(colour + rng.uniform(-amount, amount, size=3), 0.02, 0.98)


def car_parts(rng: np.random.Generator) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """A random car: its paint colour and (centre, half size) of body and cabin boxes in the car frame
    (origin on the ground under the car's centre, y down, z forward)."""
    colour = jitter(rng, _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))], 0.04)
    length, width = rng.uniform(3.8, 4.7), rng.uniform(1.7, 1.9)
    parts = [
        (np.array([0.0, -0.5, 0.0]), np.array([width / 2, 0.42, length / 2])),
        (np.array([0.0, -1.22, -0.15 * length]), np.array([width / 2 - 0.08, 0.32, length * 0.27])),
    ]
    return colour, parts


CAR_TRIM = np.array([0.08, 0.1, 0.12])


def make_agents(
    path: RoadPath,
    drive: Drive,
    rng: np.random.Generator,
    layout: RoadLayout,
    vehicles: int,
    pedestrians: int,
    s_range: tuple[float, float],
) -> Agents:
    """Oncoming cars, one car leading the ego vehicle, and pedestrians walking along or across."""
    fields: dict[str, list] = {k: [] for k in Agents.__dataclass_fields__}
    s_end = float(drive.s[-1])
    duration = float(drive.times[-1])

    def agent(s0, speed_s, lateral0, speed_lat, yaw_offset, gap=np.nan, delay=0.0) -> int:
        for key, value in zip(
            ("s0", "speed_s", "lateral0", "speed_lat", "yaw_offset", "follow_gap", "follow_delay"),
            (s0, speed_s, lateral0, speed_lat, yaw_offset, gap, delay),
        ):
            fields[key].append(value)
        return len(fields["s0"]) - 1

    def part(index, offset, half, material, color_a, color_b) -> None:
        for key, value in zip(
            (
                "part_agent",
                "part_offset",
                "part_half",
                "part_material",
                "part_color_a",
                "part_color_b",
                "part_seed",
            ),
            (index, offset, half, int(material), color_a, color_b, int(rng.integers(1 << 30))),
        ):
            fields[key].append(value)

    def car(index) -> None:
        colour, parts = car_parts(rng)
        for local, half in parts:
            part(index, local, half, Material.CAR, colour, CAR_TRIM)

    # Oncoming traffic drives as one platoon (common speed, gaps >= 9 m) so that cars never overlap.
    platoon_speed = rng.uniform(5.0, 12.0)
    platoon_start = s_range[0] + 10.0 + rng.uniform(0.0, 20.0)
    s_oncoming = platoon_start + np.cumsum(rng.uniform(9.0, 30.0, size=max(vehicles - 1, 0)))
    for k in range(vehicles):
        if k == 0:
            gap, delay = rng.uniform(14.0, 24.0), rng.uniform(0.2, 0.6)
            index = agent(0.0, 0.0, rng.uniform(-0.2, 0.2), 0.0, 0.0, gap=gap, delay=delay)
        else:
            s0 = s_oncoming[k - 1] + platoon_speed * duration * 0.5
            index = agent(s0, -platoon_speed, -3.5 + rng.uniform(-0.15, 0.15), 0.0, np.pi)
        car(index)
    for _ in range(pedestrians):
        height = rng.uniform(1.55, 1.9)
        if rng.random() < 0.25:
            # Crossing the road well ahead of where the ego car ends up.
            s0 = s_end + rng.uniform(10.0, 35.0)
            speed = rng.uniform(0.8, 1.6) * rng.choice([-1.0, 1.0])
            lateral0 = rng.uniform(layout.road_left, layout.road_right)
            index = agent(s0, 0.0, lateral0, speed, np.sign(speed) * np.pi / 2)
        else:
            side = rng.choice([-1.0, 1.0])
            edge = layout.road_right if side > 0 else layout.road_left
            speed = rng.uniform(0.8, 1.7) * rng.choice([-1.0, 1.0])
            s0 = rng.uniform(s_range[0] + 5, min(s_range[1], s_end + 60.0))
            index = agent(s0, speed, edge + side * rng.uniform(0.7, 2.6), 0.0, 0.0 if speed > 0 else np.pi)
        shirt, trousers = rng.uniform(0.1, 0.9, size=3), rng.uniform(0.05, 0.5, size=3)
        legs = height * 0.47
        part(
            index,
            np.array([0.0, -legs / 2, 0.0]),
            np.array([0.17, legs / 2, 0.12]),
            Material.PERSON,
            trousers,
            trousers * 0.7,
        )
        torso = height * 0.53
        part(
            index,
            np.array([0.0, -legs - torso / 2, 0.0]),
            np.array([0.23, torso / 2, 0.14]),
            Material.PERSON,
            shirt,
            np.array([0.85, 0.65, 0.5]),
        )
    arrays = {}
    for key, values in fields.items():
        if key.startswith("part_") and key in ("part_offset", "part_half", "part_color_a", "part_color_b"):
            arrays[key] = np.asarray(values, dtype=np.float64).reshape(-1, 3)
        elif key in ("part_agent", "part_material", "part_seed"):
            arrays[key] = np.asarray(values, dtype=np.int64)
        else:
            arrays[key] = np.asarray(values, dtype=np.float64)
    return Agents(**arrays)
