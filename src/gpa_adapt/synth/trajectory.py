"""The road centre line and the vehicle's drive along it (numpy, float64).

The road frame has the ground at ``y = camera_height`` (y down), the path in the ``x``/``z`` plane
and the camera starting at the origin looking along ``+z``. The path is parametrised by arc length
``s``: its curvature is a seeded sequence of straight runs, gentle curves and 90-degree turns. The
speed profile is a seeded cruise speed multiplied by stop envelopes that are exactly zero inside each
stop, so stopped frames have bit-identical poses. Braking pitches the camera slightly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Drive", "RoadPath", "make_drive", "make_path", "yaw_pitch_rotation"]

_PATH_STEP = 0.25  # metres between stored path samples


@dataclass(frozen=True)
class RoadPath:
    """Centre line of the ego lane: samples ``s`` (K,), positions ``xz`` (K, 2), ``heading`` (K,).

    Heading ``h`` means the forward direction ``(sin h, cos h)`` in ``(x, z)``; right is ``(cos h, -sin h)``.
    """

    s: np.ndarray
    xz: np.ndarray
    heading: np.ndarray

    def at(self, s_query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``(..., 2)`` and headings ``(...)`` at arc lengths ``s_query`` (linear interpolation)."""
        s_query = np.asarray(s_query, dtype=np.float64)
        x = np.interp(s_query, self.s, self.xz[:, 0])
        z = np.interp(s_query, self.s, self.xz[:, 1])
        return np.stack([x, z], axis=-1), np.interp(s_query, self.s, self.heading)

    def offset(self, s_query: np.ndarray, lateral: np.ndarray) -> np.ndarray:
        """Points ``(..., 2)`` at arc length ``s_query`` and signed lateral offset (metres, + = right)."""
        xz, heading = self.at(s_query)
        right = np.stack([np.cos(heading), -np.sin(heading)], axis=-1)
        return xz + right * np.asarray(lateral, dtype=np.float64)[..., None]


def _cosine_ramp(x: np.ndarray) -> np.ndarray:
    """0 for x <= 0, 1 for x >= 1, smooth (zero slope at both ends) in between."""
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(x, 0.0, 1.0))


def make_path(
    length_ahead: float, length_behind: float, rng: np.random.Generator, curviness: float, turns: bool
) -> RoadPath:
    """Seeded road centre line covering ``[-length_behind, length_ahead]`` metres of arc length.

    The first 8 m are straight; then straight runs alternate with curves (radius 80..250 m divided by
    ``curviness``) and, when ``turns`` is set, 90-degree turns (radius 14..24 m).
    """
    s = np.arange(-length_behind, length_ahead + _PATH_STEP, _PATH_STEP)
    curvature = np.zeros_like(s)
    cursor = 8.0
    while cursor < length_ahead:
        cursor += rng.uniform(4.0, 25.0)
        kind = rng.choice(["curve", "turn"], p=[0.55, 0.45] if turns else [1.0, 0.0])
        sign = rng.choice([-1.0, 1.0])
        if kind == "curve" and curviness > 0:
            radius = rng.uniform(80.0, 250.0) / curviness
            length = rng.uniform(25.0, 70.0)
            angle = sign * length / radius
        elif kind == "turn":
            radius = rng.uniform(14.0, 24.0)
            angle = sign * np.pi / 2
            length = abs(angle) * radius * 1.25
        else:
            continue
        ramp = min(6.0, length / 3)
        rise = _cosine_ramp((s - cursor) / ramp) * (1.0 - _cosine_ramp((s - cursor - length + ramp) / ramp))
        area = rise.sum() * _PATH_STEP
        if area > 0:
            curvature += rise * (angle / area)
        cursor += length
    heading = np.concatenate([[0.0], np.cumsum(0.5 * (curvature[1:] + curvature[:-1]) * _PATH_STEP)])
    forward = np.stack([np.sin(heading), np.cos(heading)], axis=-1)
    steps = 0.5 * (forward[1:] + forward[:-1]) * _PATH_STEP
    xz = np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
    origin = int(np.argmin(np.abs(s)))
    heading = heading - heading[origin]
    xz = xz - xz[origin]
    return RoadPath(s=s - s[origin], xz=xz, heading=heading)


@dataclass(frozen=True)
class Drive:
    """The ego vehicle's drive: per-frame ``times`` (N,), arc length ``s`` (N,), ``speed`` (N,),
    camera ``pitch`` (N,) and a dense speed profile (``dense_t``, ``dense_s``) used to extrapolate
    the arc length of vehicles that follow the ego car."""

    times: np.ndarray
    s: np.ndarray
    speed: np.ndarray
    pitch: np.ndarray
    dense_t: np.ndarray
    dense_s: np.ndarray

    def s_at(self, t: np.ndarray) -> np.ndarray:
        """Ego arc length at arbitrary times (linear extrapolation at the start speed before t=0)."""
        t = np.asarray(t, dtype=np.float64)
        before = self.dense_s[0] + (t - self.dense_t[0]) * self.speed[0]
        return np.where(t < self.dense_t[0], before, np.interp(t, self.dense_t, self.dense_s))


def make_drive(
    frames: int, fps: float, speed: float, stops: int | None, rng: np.random.Generator, substeps: int = 20
) -> Drive:
    """Seeded speed profile sampled at ``frames`` frames of ``1 / fps`` seconds.

    Cruise speed varies smoothly in ``[0.6, 1.2] * speed`` (knots every 4 s). ``stops`` full stops
    (default: one per 25 s, at least one when the sequence lasts 1.5 s or more) are spread over the
    sequence; inside a stop the speed is exactly 0 for at least three frames.
    """
    duration = (frames - 1) / fps
    dense_t = np.arange((frames - 1) * substeps + 1, dtype=np.float64) / (fps * substeps)
    knots_t = np.arange(0.0, duration + 8.0, 4.0)
    knots_v = speed * rng.uniform(0.6, 1.2, size=knots_t.shape)
    segment = np.clip(np.searchsorted(knots_t, dense_t, side="right") - 1, 0, len(knots_t) - 2)
    local = (dense_t - knots_t[segment]) / 4.0
    cruise = knots_v[segment] + (knots_v[segment + 1] - knots_v[segment]) * _cosine_ramp(local)
    if stops is None:
        stops = max(1, round(duration / 25.0)) if duration >= 1.5 else 0
    envelope = np.ones_like(dense_t)
    if stops > 0 and duration > 0:
        slot = duration / stops
        hold = max(3.0 / fps, min(4.0, 0.18 * slot))
        ramp = min(3.0, 0.2 * slot)
        for index in range(stops):
            centre = slot * (index + 0.5) + rng.uniform(-0.1, 0.1) * slot
            start, end = centre - hold / 2, centre + hold / 2
            down = 1.0 - _cosine_ramp((dense_t - (start - ramp)) / ramp)
            up = _cosine_ramp((dense_t - end) / ramp)
            envelope *= np.where(dense_t < centre, down, up)
    velocity = cruise * envelope
    dense_s = np.concatenate([[0.0], np.cumsum(0.5 * (velocity[1:] + velocity[:-1]) / (fps * substeps))])
    acceleration = np.gradient(velocity, dense_t) if len(dense_t) > 1 else np.zeros_like(velocity)
    acceleration[velocity == 0.0] = 0.0
    pitch = np.clip(0.004 * acceleration, -0.03, 0.03)
    idx = np.arange(frames) * substeps
    return Drive(
        times=dense_t[idx],
        s=dense_s[idx],
        speed=velocity[idx],
        pitch=pitch[idx],
        dense_t=dense_t,
        dense_s=dense_s,
    )


def yaw_pitch_rotation(yaw: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """Camera-to-road rotations ``(N, 3, 3)``: yaw about +y (down), then pitch about the camera x axis."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    zeros, ones = np.zeros_like(yaw), np.ones_like(yaw)
    r_yaw = np.stack([cy, zeros, sy, zeros, ones, zeros, -sy, zeros, cy], -1).reshape(-1, 3, 3)
    r_pitch = np.stack([ones, zeros, zeros, zeros, cp, -sp, zeros, sp, cp], -1).reshape(-1, 3, 3)
    return r_yaw @ r_pitch
