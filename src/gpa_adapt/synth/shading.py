"""Surface colours: one procedural pattern per :class:`~gpa_adapt.synth.scene.Material`, plus the sky.

Patterns read surface coordinates in metres (``u``, ``v``), world ``x``/``z`` on the ground, road
coordinates (``s``, ``lateral``), the pixel footprint and per-object colours and seeds. Lighting is a
fixed sun (Lambert + ambient), so a static point's colour is the same from every viewpoint.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from gpa_adapt.synth.noise import fbm, grid_lines, hash_unit, stripe_coverage, value_noise
from gpa_adapt.synth.scene import Material, RoadLayout

__all__ = ["SUN_DIRECTION", "Surface", "shade_surfaces", "sky_colour"]

SUN_DIRECTION = torch.nn.functional.normalize(torch.tensor([0.5, -0.8, -0.35]), dim=0)
"""Unit vector towards the sun in the road frame (y down, so the sun is above)."""


@dataclass
class Surface:
    """Per-pixel surface samples for the pixels being shaded (F of them): ``material`` (F,) int64,
    ``u``/``v`` (F,) face coordinates, ``x``/``z`` road-frame position, ``s``/``lateral`` road
    coordinates, ``footprint`` (F,) metres per pixel, ``seed`` (F,) int64, ``color_a``/``color_b``
    (F, 3), ``axis`` (F,) face axis (1 = horizontal face, -1 = ground), ``normal`` (F, 3)."""

    material: Tensor
    u: Tensor
    v: Tensor
    x: Tensor
    z: Tensor
    s: Tensor
    lateral: Tensor
    footprint: Tensor
    seed: Tensor
    color_a: Tensor
    color_b: Tensor
    axis: Tensor
    normal: Tensor

    def take(self, keep: Tensor | slice) -> Surface:
        """Subset by index tensor, mask or slice (a slice gives views, no copies)."""
        return Surface(**{k: getattr(self, k)[keep] for k in self.__dataclass_fields__})


def _mix(a: Tensor, b: Tensor, w: Tensor) -> Tensor:
    return a + (b - a) * w[..., None]


def _grey(value: Tensor) -> Tensor:
    return value[:, None].expand(-1, 3)


def _periodic_box(x: Tensor, period: float, length: float, footprint: Tensor) -> Tensor:
    """Antialiased coverage of ``[0, length]`` repeated every ``period`` (for dashed lines)."""
    phase = torch.remainder(x, period)
    first = stripe_coverage(phase, 0.0, length, footprint)
    wrapped = stripe_coverage(phase - period, 0.0, length, footprint)
    blend = ((0.5 - footprint / period) * 4.0).clamp(0.0, 1.0)
    return blend * (first + wrapped).clamp_max(1.0) + (1.0 - blend) * (length / period)


def _road(p: Surface, layout: RoadLayout, snow: bool) -> Tensor:
    if snow:
        wide = p.footprint.clamp_min(0.4)
        tracks = sum(stripe_coverage(p.lateral, c - 0.3, c + 0.3, wide) for c in (-4.3, -2.7, -0.8, 0.8))
        base = 0.92 - 0.05 * tracks + 0.015 * fbm(p.x, p.z, p.seed, p.footprint, 0.7, 4)
        return _grey(base) * torch.tensor([0.97, 0.98, 1.0])
    grain = fbm(p.x, p.z, p.seed, p.footprint, 1.0, 5)
    patches = fbm(p.x, p.z, p.seed + 7, p.footprint, 0.08, 3)
    base = 0.33 + 0.1 * grain + 0.04 * patches
    colour = _grey(base) * torch.tensor([1.0, 1.0, 1.04])
    paint = torch.zeros_like(base)
    for centre, width, dashed in layout.lines:
        line = stripe_coverage(p.lateral, centre - width / 2, centre + width / 2, p.footprint)
        if dashed:
            line = line * _periodic_box(p.s, layout.dash_period, layout.dash_length, p.footprint)
        paint = torch.maximum(paint, line)
    return _mix(colour, torch.full_like(colour, 0.88), paint * (0.85 + 0.15 * grain.clamp(-1, 1)))


def _sidewalk(p: Surface, layout: RoadLayout, snow: bool) -> Tensor:
    across = p.lateral.abs()
    joints = torch.maximum(
        grid_lines(across, 0.6, 0.025, p.footprint), grid_lines(p.s, 0.6, 0.025, p.footprint)
    )
    tile = hash_unit(torch.floor(across / 0.6).long(), torch.floor(p.s / 0.6).long(), p.seed)
    tile_weight = ((0.5 - p.footprint / 0.6) * 4.0).clamp(0.0, 1.0)
    base = 0.55 + 0.08 * tile_weight * (tile - 0.5) + 0.06 * fbm(p.x, p.z, p.seed + 3, p.footprint, 2.0, 4)
    if snow:
        base = 0.93 + 0.02 * (base - 0.55)
        return _grey(base - 0.05 * joints)
    return _grey(base - 0.22 * joints) * torch.tensor([1.02, 1.0, 0.96])


def _grass(p: Surface, snow: bool) -> Tensor:
    n = fbm(p.x, p.z, p.seed + 11, p.footprint, 1.5, 5)
    if snow:
        return _grey(0.94 + 0.03 * n)
    return torch.stack([0.25 + 0.08 * n, 0.42 + 0.12 * n, 0.15 + 0.05 * n], dim=-1)


def _kerb(p: Surface) -> Tensor:
    return _grey(0.68 + 0.08 * fbm(p.u, p.v, p.seed + 5, p.footprint, 3.0, 4))


def _facade(p: Surface) -> Tensor:
    roof = p.axis == 1
    across = p.u
    up = p.v
    bricks_row = torch.floor(up / 0.3)
    shifted = across + 0.35 * torch.remainder(bricks_row, 2.0)
    mortar = torch.maximum(
        grid_lines(up, 0.3, 0.03, p.footprint), grid_lines(shifted, 0.7, 0.03, p.footprint)
    )
    brick = hash_unit(torch.floor(shifted / 0.7).long(), bricks_row.long(), p.seed)
    brick_weight = ((0.5 - p.footprint / 0.3) * 4.0).clamp(0.0, 1.0)
    dirt = fbm(across, up, p.seed + 1, p.footprint, 0.5, 4)
    wall = p.color_a * (0.9 + 0.15 * brick_weight * (brick - 0.5) + 0.12 * dirt - 0.25 * mortar)[:, None]
    win_x = stripe_coverage(torch.remainder(across, 2.6), 0.6, 1.9, p.footprint)
    win_y = stripe_coverage(torch.remainder(up, 3.2), 0.9, 2.5, p.footprint)
    window = win_x * win_y * (up > 1.5).float()
    glass_noise = fbm(across, up, p.seed + 2, p.footprint, 1.0, 2)
    glass = p.color_b * (1.0 + 0.35 * glass_noise)[:, None]
    frame_x = stripe_coverage(torch.remainder(across, 2.6), 0.5, 2.0, p.footprint)
    frame_y = stripe_coverage(torch.remainder(up, 3.2), 0.8, 2.6, p.footprint)
    frame = (frame_x * frame_y * (up > 1.5).float() - window).clamp_min(0.0)
    colour = _mix(_mix(wall, torch.full_like(wall, 0.85), frame), glass, window)
    if roof.any():
        q = p.take(roof)
        colour[roof] = _grey(0.35 + 0.08 * fbm(q.u, q.v, q.seed + 9, q.footprint, 1.0, 4))
    return colour


def _crate(p: Surface) -> Tensor:
    planks = grid_lines(p.u + p.v, 0.15, 0.02, p.footprint)
    checker_u = torch.remainder(torch.floor(p.u / 0.3) + torch.floor(p.v / 0.3), 2.0)
    checker_weight = ((0.5 - p.footprint / 0.3) * 4.0).clamp(0.0, 1.0)
    grain = fbm(p.u, p.v, p.seed, p.footprint, 2.0, 4)
    colour = _mix(p.color_a, p.color_b, 0.5 + checker_weight * (checker_u - 0.5))
    return colour * (1.0 + 0.15 * grain - 0.35 * planks)[:, None]


def _metal(p: Surface) -> Tensor:
    bands = grid_lines(p.v, 0.8, 0.06, p.footprint)
    grain = fbm(p.u, p.v, p.seed, p.footprint, 4.0, 3)
    return p.color_a * (1.0 + 0.12 * grain - 0.3 * bands)[:, None]


def _bark(p: Surface) -> Tensor:
    streaks = fbm(p.u * 4.0, p.v * 0.7, p.seed, p.footprint * 4.0, 2.0, 4)
    return p.color_a * (1.0 + 0.35 * streaks)[:, None]


def _foliage(p: Surface) -> Tensor:
    leaves = fbm(p.u + 0.3 * p.v, p.v - 0.2 * p.u, p.seed, p.footprint, 1.2, 6)
    return _mix(p.color_a, p.color_b, (0.5 - 0.6 * leaves).clamp(0.0, 1.0))


def _car(p: Surface) -> Tensor:
    panels = grid_lines(p.u, 1.1, 0.03, p.footprint)
    grain = fbm(p.u, p.v, p.seed, p.footprint, 1.5, 4)
    lower = (p.v < 0.2).float() * (p.axis != 1).float()
    colour = _mix(p.color_a, p.color_b, 0.6 * lower)
    return colour * (1.0 + 0.12 * grain - 0.3 * panels)[:, None]


def _person(p: Surface) -> Tensor:
    folds = fbm(p.u, p.v, p.seed, p.footprint, 3.0, 3)
    return p.color_a * (1.0 + 0.2 * folds)[:, None]


def shade_surfaces(p: Surface, layout: RoadLayout, snow: bool, ambient: float = 0.45) -> Tensor:
    """Linear RGB ``(F, 3)`` for every surface sample: pattern colour times sun + ambient lighting."""
    colour = torch.zeros(p.material.shape[0], 3)
    patterns: dict[Material, Callable[[Surface], Tensor]] = {
        Material.ROAD: lambda q: _road(q, layout, snow),
        Material.SIDEWALK: lambda q: _sidewalk(q, layout, snow),
        Material.GRASS: lambda q: _grass(q, snow),
        Material.KERB: lambda q: _grey(0.9 + 0.02 * (_kerb(q)[:, 0] - 0.68)) if snow else _kerb(q),
        Material.FACADE: _facade,
        Material.CRATE: _crate,
        Material.METAL: _metal,
        Material.BARK: _bark,
        Material.FOLIAGE: _foliage,
        Material.CAR: _car,
        Material.PERSON: _person,
    }
    order = torch.argsort(p.material, stable=True)
    grouped = p.take(order)
    counts = torch.bincount(grouped.material, minlength=len(Material)).tolist()
    ends = torch.cumsum(torch.tensor(counts), 0).tolist()
    sorted_colour = torch.zeros_like(colour)
    for material, pattern in patterns.items():
        start, end = ends[material] - counts[material], ends[material]
        if end > start:
            sorted_colour[start:end] = pattern(grouped.take(slice(start, end)))
    colour[order] = sorted_colour
    if snow:
        roof = (p.axis == 1) & (p.normal[:, 1] < 0)
        colour[roof] = _grey(0.9 + 0.03 * fbm(p.x[roof], p.z[roof], p.seed[roof], p.footprint[roof], 1.0, 3))
    light = ambient + (1.0 - ambient) * (p.normal @ SUN_DIRECTION).clamp_min(0.0)
    return colour * light[:, None]


def sky_colour(directions: Tensor, overcast: float, horizon: Tensor, zenith: Tensor) -> Tensor:
    """Sky RGB ``(P, 3)`` from road-frame ray directions: elevation gradient plus direction-fixed clouds."""
    unit = torch.nn.functional.normalize(directions, dim=-1)
    elevation = (-unit[:, 1]).clamp_min(0.0)
    colour = _mix(
        horizon.expand(unit.shape[0], 3), zenith.expand(unit.shape[0], 3), (elevation * 2.5).clamp_max(1.0)
    )
    height = elevation + 0.08
    cu, cv = unit[:, 0] / height, unit[:, 2] / height
    clouds = value_noise(cu * 1.5, cv * 1.5, 4242) * 0.6 + value_noise(cu * 4.0, cv * 4.0, 777) * 0.4
    cover = ((clouds - 0.55 + 0.4 * overcast) * 3.0).clamp(0.0, 1.0)
    return _mix(colour, torch.full_like(colour, 0.92), cover * 0.8)
