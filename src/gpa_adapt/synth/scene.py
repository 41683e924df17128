"""What a synthetic street is made of: materials, the road's lateral layout, boxes, agents, the world.

Everything is placed relative to the :class:`~gpa_adapt.synth.trajectory.RoadPath` (arc length ``s``,
lateral offset ``+`` = right of the ego lane centre). Static objects are oriented boxes; moving agents
are groups of boxes whose pose is a function of time (:meth:`World.boxes_at`). The placement rules
that fill a world are in :mod:`gpa_adapt.synth.world`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import torch
from torch import Tensor

from gpa_adapt.synth.trajectory import Drive, RoadPath

__all__ = ["Agents", "Boxes", "Material", "RoadLayout", "World"]


class Material(IntEnum):
    """Surface pattern families (see :mod:`gpa_adapt.synth.shading`)."""

    ROAD = 0
    SIDEWALK = 1
    GRASS = 2
    KERB = 3
    FACADE = 4
    CRATE = 5
    METAL = 6
    BARK = 7
    FOLIAGE = 8
    CAR = 9
    PERSON = 10


@dataclass(frozen=True)
class RoadLayout:
    """Lateral layout (metres, + = right of the ego lane centre).

    Ego lane ``[-1.75, 1.75]``, oncoming lane ``[-5.25, -1.75]``, a parking strip on the right up to
    ``road_right``; raised sidewalks (``kerb_height``) of ``sidewalk_width`` beyond both edges, then
    verge. Painted lines are ``(lateral, width, dashed)``.
    """

    road_left: float = -5.75
    road_right: float = 4.25
    sidewalk_width: float = 3.0
    kerb_height: float = 0.15
    lines: tuple[tuple[float, float, bool], ...] = (
        (-5.5, 0.12, False),
        (-1.75, 0.12, True),
        (1.75, 0.12, False),
    )
    dash_length: float = 3.0
    dash_period: float = 9.0


@dataclass
class Boxes:
    """Oriented boxes (yaw about +y): ``center`` (M, 3), ``half`` (M, 3) half sizes along the box's
    (right, down, forward) axes, ``yaw`` (M,), ``material`` (M,) int64, ``color_a``/``color_b`` (M, 3)
    base and accent colours, ``seed`` (M,) int64 texture seeds, ``agent`` (M,) int64 (-1 = static)."""

    center: Tensor
    half: Tensor
    yaw: Tensor
    material: Tensor
    color_a: Tensor
    color_b: Tensor
    seed: Tensor
    agent: Tensor

    def __len__(self) -> int:
        return int(self.center.shape[0])

    @staticmethod
    def from_numpy(rows: dict[str, np.ndarray]) -> Boxes:
        """Build from numpy arrays with the field names above."""
        floats = ("center", "half", "yaw", "color_a", "color_b")
        return Boxes(
            **{
                k: torch.as_tensor(np.asarray(v), dtype=torch.float32 if k in floats else torch.int64)
                for k, v in rows.items()
            }
        )

    def select(self, keep: Tensor) -> Boxes:
        """Subset by a boolean mask or index tensor."""
        return Boxes(**{k: getattr(self, k)[keep] for k in self.__dataclass_fields__})

    @staticmethod
    def cat(parts: list[Boxes]) -> Boxes:
        """Concatenate several box sets."""
        return Boxes(**{k: torch.cat([getattr(p, k) for p in parts]) for k in Boxes.__dataclass_fields__})


@dataclass
class Agents:
    """Moving agents, each one or more box parts in its own frame.

    Per agent (A,): ``s0`` arc length at t=0, ``speed_s`` along-road speed (m/s, negative = towards
    the ego start), ``lateral0``, ``speed_lat`` lateral speed, ``yaw_offset`` (0 = facing along the
    road, pi = oncoming, +-pi/2 = crossing), ``follow_gap`` (NaN unless the agent follows the ego car at
    that gap, ``follow_delay`` seconds ahead of its speed profile). Per part (Q,): ``part_agent``,
    ``part_offset`` (Q, 3) in the agent frame, ``part_half``, ``part_material``, ``part_color_a``,
    ``part_color_b``, ``part_seed``.
    """

    s0: np.ndarray
    speed_s: np.ndarray
    lateral0: np.ndarray
    speed_lat: np.ndarray
    yaw_offset: np.ndarray
    follow_gap: np.ndarray
    follow_delay: np.ndarray
    part_agent: np.ndarray
    part_offset: np.ndarray
    part_half: np.ndarray
    part_material: np.ndarray
    part_color_a: np.ndarray
    part_color_b: np.ndarray
    part_seed: np.ndarray

    def __len__(self) -> int:
        return len(self.s0)


@dataclass
class World:
    """A street: its centre line, layout, static boxes and agents, plus the ground height (road frame)."""

    path: RoadPath
    drive: Drive
    layout: RoadLayout
    static: Boxes
    agents: Agents
    ground_y: float
    snow_ground: bool = False
    seed: int = 0
    extras: dict = field(default_factory=dict)

    def ground_at(self, s: np.ndarray) -> np.ndarray:
        """Road-frame y of the road surface at arc lengths ``s`` (``ground_y`` on a flat road)."""
        return self.ground_y - self.path.height(s)

    def boxes_at(self, time: float) -> Boxes:
        """Static boxes plus every agent part posed at ``time`` seconds."""
        if len(self.agents) == 0:
            return self.static
        return Boxes.cat([self.static, self._agent_boxes(time)])

    def _agent_boxes(self, time: float) -> Boxes:
        a = self.agents
        s = a.s0 + a.speed_s * time
        following = ~np.isnan(a.follow_gap)
        if following.any():
            lead = self.drive.s_at(np.full(following.sum(), time) + a.follow_delay[following])
            s[following] = lead + a.follow_gap[following]
        lateral = a.lateral0 + a.speed_lat * time
        xz = self.path.offset(s, lateral)
        _, heading = self.path.at(s)
        yaw = heading + a.yaw_offset
        part_yaw = yaw[a.part_agent]
        c, sn = np.cos(part_yaw), np.sin(part_yaw)
        off = a.part_offset
        world_x = xz[a.part_agent, 0] + c * off[:, 0] + sn * off[:, 2]
        world_z = xz[a.part_agent, 1] - sn * off[:, 0] + c * off[:, 2]
        ground = self.ground_y if self.path.elevation is None else self.ground_at(s)[a.part_agent]
        center = np.stack([world_x, ground + off[:, 1], world_z], axis=-1)
        return Boxes.from_numpy(
            {
                "center": center,
                "half": a.part_half,
                "yaw": part_yaw,
                "material": a.part_material,
                "color_a": a.part_color_a,
                "color_b": a.part_color_b,
                "seed": a.part_seed,
                "agent": a.part_agent,
            }
        )
