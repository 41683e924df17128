"""Ray casting against a road with an elevation profile (the ``hills`` route): :func:`intersect_terrain`.

The road surface is the plane ``y = ground_y`` on a flat path (:func:`intersect_road`, closed-form
plane hits). On a path with an elevation profile it is the height field ``y = ground_y - h(s)`` with
``s`` the arc length of the point's nearest path position (:meth:`RoadFrame.coords`), raised by the
kerb height off the roadway; :func:`intersect_terrain` finds each ray's first crossing of it by
bounded Newton marching (at most twice the step that the steepest grade allows, so that grazing rays
do not pass over hill tops they touch; slow grazing rays continue by certified chains of safe steps)
followed by Illinois regula falsi inside the bracket, to ~1e-5 m. A ray's search never depends on
what lies in front of it, so moving agents change only their own pixels. Rays unresolved after the
iteration budget (rare grazing ones) count as misses (sky, depth 0). Because ``s`` comes from the
nearest 1 m polyline segment, the height field has millimetre-to-centimetre steps far to the side of
curves; they are part of the surface (the same for every view), so depth stays exact.
"""

from __future__ import annotations

import torch
from torch import Tensor

from gpa_adapt.synth.raycast import RoadFrame, RoadHits, _kerb_face
from gpa_adapt.synth.scene import RoadLayout

__all__ = ["intersect_terrain"]

_MARCH_FACTOR = 2.0
"""Longest marching step in safe steps. A longer Newton step may pass over a hill top that a grazing ray
touches. Against a certified search (safe steps only) the depth differs on <= 0.005 % of the pixels of
30-frame 48x160 hills renders (grazing rays), a factor 4 on up to 0.05 %."""
_SHORT_STEP = 0.5
"""Newton steps up to this many metres are always taken (no hill top fits in them; without this, rays
nearly tangent to the surface would creep on by safe steps)."""
_CHAIN_AFTER = 8
"""Iterations after which rays still marching advance by certified chains of steps (see _chain)."""
_GRADE_SLACK = 1.5
"""Bound on d(arc length)/d(horizontal distance) off the centre line (lateral stretch on curves)."""


def _surface_gap(
    origin: Tensor, dirs: Tensor, road: RoadFrame, level: float, t: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Height of ray points above the surface ``y = level - h(s)`` (positive above it), and ``s``, lateral."""
    p = origin + t[:, None] * dirs
    s, lateral = road.coords(p[:, [0, 2]])
    return level - road.height(s) - p[:, 1], s, lateral


def _chain(
    origin: Tensor,
    d: Tensor,
    road: RoadFrame,
    level: float,
    lo: Tensor,
    gap_lo: Tensor,
    s_lo: Tensor,
    bound: Tensor,
    links: int = 12,
    tol: float = 1e-5,
) -> tuple[Tensor, ...]:
    """Certified multi-step march of rays ``(M, 3)`` from ``lo``: the next ``links`` safe steps, predicted
    from the local slope of the gap (a ray leaving the surface at rate ``a`` has safe steps growing by
    ``1 + a / bound``), evaluated in one batch. The march advances over every link whose start point's
    actual safe step covers it, up to the first point at or below the surface. Returns the new ``lo``,
    its gap and ``s``, the point below the surface (``hi``, its gap; inf where none), whether the march
    touched the surface (a hit at the new ``lo``) and the lateral there.
    """
    M = d.shape[0]
    k = torch.arange(1, links + 1, dtype=torch.float32)
    leaving = -(d[:, 1] + road.grade(s_lo) * (road.tangent(s_lo) * d[:, [0, 2]]).sum(-1))
    growth = 1.0 + 0.9 * leaving.clamp_min(0.0) / bound
    first = gap_lo / bound
    spacing = torch.where(
        growth[:, None] > 1.0 + 1e-6,
        first[:, None] * (growth[:, None] ** k - 1.0) / (growth[:, None] - 1.0).clamp_min(1e-6),
        first[:, None] * k,
    )
    ts = lo[:, None] + spacing
    gap, s_t, lat_t = _surface_gap(origin, d.repeat_interleave(links, 0), road, level, ts.reshape(-1))
    gap, s_t, lat_t = gap.reshape(M, links), s_t.reshape(M, links), lat_t.reshape(M, links)
    prev_t = torch.cat([lo[:, None], ts[:, :-1]], 1)
    prev_gap = torch.cat([gap_lo[:, None], gap[:, :-1]], 1)
    certified = (prev_gap > 0) & (prev_gap + 1e-5 >= bound[:, None] * (ts - prev_t))
    reached = torch.cumprod(certified.long(), 1).bool()
    touch = gap.abs() < tol
    event = reached & ((gap < 0) | touch)
    has_event = event.any(1)
    first = torch.where(has_event, event.float().argmax(1), reached.sum(1) - 1)
    pick = first[:, None]
    t_at, gap_at, s_at = ts.gather(1, pick)[:, 0], gap.gather(1, pick)[:, 0], s_t.gather(1, pick)[:, 0]
    touched = has_event & touch.gather(1, pick)[:, 0]
    crossed = has_event & ~touched
    before_t, before_gap = prev_t.gather(1, pick)[:, 0], prev_gap.gather(1, pick)[:, 0]
    before_s = torch.cat([s_lo[:, None], s_t[:, :-1]], 1).gather(1, pick)[:, 0]
    new_lo = torch.where(crossed, before_t, t_at)
    new_gap = torch.where(crossed, before_gap, gap_at)
    new_s = torch.where(crossed, before_s, s_at)
    hi = torch.where(crossed, t_at, torch.full_like(t_at, float("inf")))
    gap_hi = torch.where(crossed, gap_at, torch.zeros_like(gap_at))
    return new_lo, new_gap, new_s, hi, gap_hi, touched, lat_t.gather(1, pick)[:, 0]


def _first_crossing(
    origin: Tensor,
    dirs: Tensor,
    road: RoadFrame,
    level: float,
    lo: Tensor,
    gap_lo: Tensor,
    s_lo: Tensor,
    cap: Tensor,
    iterations: int,
    tol: float = 1e-5,
) -> tuple[Tensor, Tensor, Tensor]:
    """First ray parameter in ``(lo, cap]`` where rays ``(R, 3)`` reach the surface ``y = level - h(s)``.

    ``gap_lo`` (R,) > 0 is the height above the surface at ``lo`` and ``s_lo`` its arc length. Until a
    ray is below the surface it marches with the Newton step of the local grade, at least the safe
    step ``gap / (d_y + slack * max_grade * |d_xz|)`` (the surface cannot rise faster, so that step
    never passes the first crossing) and at most ``_MARCH_FACTOR`` safe steps (a longer Newton step
    could pass over a hill top; Newton steps under ``_SHORT_STEP`` are always taken); after
    ``_CHAIN_AFTER`` iterations the rays still marching (grazing
    ones, which would crawl on with small safe steps) advance by certified chains of safe steps. Once
    bracketed, Illinois regula falsi converges to ``|gap| < tol``.
    Returns ``t`` (inf = no crossing before ``cap``, or none found within ``iterations``), ``s``,
    lateral (R,).
    """
    R = dirs.shape[0]
    t_out = torch.full((R,), float("inf"))
    s_out, lat_out = torch.zeros(R), torch.zeros(R)
    # State of the rays still searching, compacted as rays finish.
    rows = torch.arange(R)
    d = dirs
    bound = (d[:, 1] + _GRADE_SLACK * road.max_grade * d[:, [0, 2]].norm(dim=-1)).clamp_min(1e-6)
    lo, gap_lo, s_lo = lo.clone(), gap_lo.clone(), s_lo.clone()
    hi, gap_hi = torch.full((R,), float("inf")), torch.zeros(R)
    side = torch.zeros(R)
    inside = torch.zeros(R, dtype=torch.bool)

    def march(d: Tensor, lo: Tensor, gap: Tensor, s_at: Tensor, bound: Tensor) -> Tensor:
        approach = d[:, 1] + road.grade(s_at) * (road.tangent(s_at) * d[:, [0, 2]]).sum(-1)
        safe = gap / bound
        newton = torch.where(approach > 1e-6, gap / approach.clamp_min(1e-6), safe)
        longest = torch.maximum(_MARCH_FACTOR * safe, torch.full_like(safe, _SHORT_STEP))
        return lo + torch.minimum(torch.maximum(newton, safe), longest)

    # Trials are never clipped to the cap: a ray's search is the same whatever lies in front of it (a
    # box, the depth limit), so the scene renders identically with and without moving agents.
    trial = march(d, lo, gap_lo, s_lo, bound)
    for iteration in range(iterations):
        # Rays that cannot reach the surface before the cap even at the steepest grade are done.
        hopeless = ~inside & (lo + gap_lo / bound >= cap)
        if hopeless.any():
            keep = torch.nonzero(~hopeless)[:, 0]
            rows, d, bound, cap, trial = rows[keep], d[keep], bound[keep], cap[keep], trial[keep]
            lo, gap_lo, s_lo, hi, gap_hi = lo[keep], gap_lo[keep], s_lo[keep], hi[keep], gap_hi[keep]
            side, inside = side[keep], inside[keep]
        if rows.numel() == 0:
            break
        if iteration >= _CHAIN_AFTER and not bool(inside.all()):
            # Rays still marching are slow (grazing) ones: march them by certified chains of steps.
            m = torch.nonzero(~inside)[:, 0]
            new_lo, new_gap, new_s, hi_m, gap_hi_m, touched, lat_m = _chain(
                origin, d[m], road, level, lo[m], gap_lo[m], s_lo[m], bound[m]
            )
            crossed = torch.isfinite(hi_m)
            hit = rows[m[touched]]
            t_out[hit], s_out[hit], lat_out[hit] = new_lo[touched], new_s[touched], lat_m[touched]
            lo[m], gap_lo[m], s_lo[m] = new_lo, new_gap, new_s
            hi[m], gap_hi[m], inside[m] = hi_m, gap_hi_m, crossed
            gone = torch.zeros(rows.numel(), dtype=torch.bool)
            gone[m] = touched | (~crossed & (new_lo >= cap[m]))
            keep = torch.nonzero(~gone)[:, 0]
            rows, d, bound, cap = rows[keep], d[keep], bound[keep], cap[keep]
            lo, gap_lo, s_lo, hi, gap_hi = lo[keep], gap_lo[keep], s_lo[keep], hi[keep], gap_hi[keep]
            side, inside = side[keep], inside[keep]
            if rows.numel() == 0:
                break
            trial = (lo * gap_hi - hi * gap_lo) / (gap_hi - gap_lo)
            marching = torch.nonzero(~inside)[:, 0]
            if marching.numel():
                step = march(d[marching], lo[marching], gap_lo[marching], s_lo[marching], bound[marching])
                trial[marching] = step
        gap, s_t, lat_t = _surface_gap(origin, d, road, level, trial)
        below = gap < 0
        converged = gap.abs() < tol
        up = ~below & ~converged
        missed = up & ~inside & (trial >= cap)
        # Illinois: halve the kept end's gap when the same end is replaced twice in a row.
        gap_hi = torch.where(up & inside & (side > 0), 0.5 * gap_hi, gap_hi)
        gap_lo = torch.where(below & inside & (side < 0), 0.5 * gap_lo, gap_lo)
        side = torch.where(up, inside.float(), torch.where(below, -inside.float(), side))
        lo, gap_lo, s_lo = (
            torch.where(up, trial, lo),
            torch.where(up, gap, gap_lo),
            torch.where(up, s_t, s_lo),
        )
        hi, gap_hi = torch.where(below, trial, hi), torch.where(below, gap, gap_hi)
        inside = inside | below
        done = converged | (inside & (hi - lo <= 1e-6 * (1.0 + lo)))
        if done.any():
            finished = rows[done]
            t_out[finished], s_out[finished], lat_out[finished] = trial[done], s_t[done], lat_t[done]
        keep = torch.nonzero(~(done | missed))[:, 0]
        rows, d, bound, cap = rows[keep], d[keep], bound[keep], cap[keep]
        lo, gap_lo, s_lo, hi, gap_hi = lo[keep], gap_lo[keep], s_lo[keep], hi[keep], gap_hi[keep]
        side, inside = side[keep], inside[keep]
        trial = (lo * gap_hi - hi * gap_lo) / (gap_hi - gap_lo)
        marching = torch.nonzero(~inside)[:, 0]
        if marching.numel():
            step = march(d[marching], lo[marching], gap_lo[marching], s_lo[marching], bound[marching])
            trial[marching] = step
    # Bracketed rays out of iterations: the last regula falsi point lies inside a tight bracket.
    late = torch.nonzero(inside)[:, 0]
    if late.numel():
        _, s_t, lat_t = _surface_gap(origin, d[late], road, level, trial[late])
        t_out[rows[late]], s_out[rows[late]], lat_out[rows[late]] = trial[late], s_t, lat_t
    return t_out, s_out, lat_out


def intersect_terrain(
    origin: Tensor,
    directions: Tensor,
    road: RoadFrame,
    layout: RoadLayout,
    ground_y: float,
    iterations: int = 7,
    limit: Tensor | None = None,
    max_depth: float = 1000.0,
    march_iterations: int = 128,
) -> RoadHits:
    """:func:`intersect_road` for a road with an elevation profile (surface ``y = ground_y - h(s)``).

    Same structure as the flat case: the ray first meets the raised surface (``kerb_height`` above the
    road level); off the roadway that is a sidewalk/verge hit, over it the ray continues to the road
    level, where it hits the road or (beyond an edge) a kerb face in between. Rays are searched up to
    ``min(limit, max_depth)``; those that rise faster than the steepest grade, or leave the band of
    possible surface heights, are skipped.
    """
    P = directions.shape[0]
    t = torch.full((P,), float("inf"))
    s = torch.zeros(P)
    lateral = torch.zeros(P)
    kerb = torch.zeros(P, dtype=torch.bool)
    kerb_side = torch.zeros(P)
    top_level = ground_y - layout.kerb_height
    y_highest = top_level - road.height_range[1]
    y_lowest = ground_y - road.height_range[0]
    dy = directions[:, 1]
    horizontal = directions[:, [0, 2]].norm(dim=-1)
    cap = torch.full((P,), max_depth)
    if limit is not None:
        cap = torch.minimum(cap, limit)
    safe_dy = torch.where(dy.abs() < 1e-12, torch.full_like(dy, 1e-12), dy)
    leave = torch.where(dy < 0, (y_highest - origin[1]) / safe_dy, (y_lowest - origin[1]) / safe_dy)
    cap = torch.minimum(cap, torch.where(dy == 0, torch.full_like(cap, float("inf")), leave))
    enter = torch.where(dy > 0, ((y_highest - origin[1]) / safe_dy).clamp_min(0.0), torch.zeros_like(dy))
    can_hit = (dy + _GRADE_SLACK * road.max_grade * horizontal > 0) & (cap > enter)
    idx = torch.nonzero(can_hit)[:, 0]

    def on_road(lat: Tensor) -> Tensor:
        return (lat >= layout.road_left) & (lat <= layout.road_right)

    dirs = directions[idx]
    lo = enter[idx]
    # Rays starting at the camera share its point; the others start where they enter the band.
    s_cam, _ = road.coords(origin[[0, 2]][None])
    gap_lo = (top_level - road.height(s_cam) - origin[1]).expand(len(idx)).clone()
    s_lo = s_cam.expand(len(idx)).clone()
    later = torch.nonzero(lo > 0)[:, 0]
    if later.numel():
        gap_lo[later], s_lo[later], _ = _surface_gap(origin, dirs[later], road, top_level, lo[later])
    t_top, s_top, lat_top = _first_crossing(
        origin, dirs, road, top_level, lo, gap_lo.clamp_min(1e-6), s_lo, cap[idx], march_iterations
    )
    found = torch.isfinite(t_top)
    side_hit = found & ~on_road(lat_top)
    sel = idx[side_hit]
    t[sel], s[sel], lateral[sel] = t_top[side_hit], s_top[side_hit], lat_top[side_hit]
    over = found & on_road(lat_top)
    rows = idx[over]
    if rows.numel():
        d = dirs[over]
        # The raised-surface hit is (nearly exactly) kerb_height above the road level.
        s_at = s_top[over]
        gap_road = ground_y - road.height(s_at) - (origin[1] + t_top[over] * d[:, 1])
        t_road, s_road, lat_road = _first_crossing(
            origin,
            d,
            road,
            ground_y,
            t_top[over],
            gap_road.clamp_min(1e-6),
            s_at,
            cap[rows],
            march_iterations,
        )
        reached = torch.isfinite(t_road)
        road_hit = reached & on_road(lat_road)
        sel = rows[road_hit]
        t[sel], s[sel], lateral[sel] = t_road[road_hit], s_road[road_hit], lat_road[road_hit]
        face_mask = reached & ~on_road(lat_road)
        face = rows[face_mask]
        if face.numel():
            t_face, s_face, lat_face = _kerb_face(
                origin,
                d[face_mask],
                road,
                layout,
                t_top[over][face_mask],
                t_road[face_mask],
                lat_top[over][face_mask],
                lat_road[face_mask],
                iterations,
            )
            t[face], s[face], lateral[face] = t_face, s_face, lat_face
            kerb[face] = True
            kerb_side[face] = torch.where(lat_road[face_mask] > 0, 1.0, -1.0)
    point = origin + torch.where(torch.isfinite(t), t, torch.zeros_like(t))[:, None] * directions
    return RoadHits(t=t, s=s, lateral=lateral, kerb=kerb, kerb_side=kerb_side, point=point)
