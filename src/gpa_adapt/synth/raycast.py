"""Vectorised analytic ray casting: camera rays, oriented boxes, and the road surface with kerbs.

Ray directions are ``K^-1 (u, v, 1)`` rotated to the road frame, i.e. their camera-frame z component is
1, so the ray parameter ``t`` of a hit *is* its metric z-depth.

The road surface is the plane ``y = ground_y`` on a flat path (:func:`intersect_road`, closed-form
plane hits); on a path with an elevation profile see :mod:`gpa_adapt.synth.terrain`.

Why this module is long: boxes and the road (with its kerb faces) are intersected by the same
chunked, screen-binned machinery and share the hit records; the height-field road lives in
:mod:`gpa_adapt.synth.terrain`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from gpa_adapt.synth.scene import Boxes, RoadLayout
from gpa_adapt.synth.trajectory import PATH_STEP, RoadPath

__all__ = [
    "BoxHits",
    "RoadFrame",
    "RoadHits",
    "camera_rays",
    "intersect_boxes",
    "intersect_boxes_dense",
    "intersect_road",
]

_CHUNK_ELEMENTS = 1 << 21


def camera_rays(K: Tensor, height: int, width: int) -> Tensor:
    """Camera-frame ray directions ``(H*W, 3)`` with z = 1, row-major over pixels (u right, v down)."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32), indexing="ij"
    )
    K = K.to(torch.float32)
    y = (v.reshape(-1) - K[1, 2]) / K[1, 1]
    x = (u.reshape(-1) - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return torch.stack([x, y, torch.ones_like(x)], dim=-1)


@dataclass
class BoxHits:
    """Nearest box hit per ray: ``t`` (P,) (inf = none), ``index`` (P,) box index, ``local`` (P, 3) hit
    point in box coordinates, ``axis`` (P,) face axis 0/1/2, ``sign`` (P,) +-1 face side."""

    t: Tensor
    index: Tensor
    local: Tensor
    axis: Tensor
    sign: Tensor


def _to_local(vectors: Tensor, yaw: Tensor) -> Tensor:
    """Rotate road-frame vectors ``(..., P, 3)`` into box frames of yaw ``(M, 1)`` -> ``(M, P, 3)``."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    x, y, z = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    return torch.stack([c * x - s * z, y.expand_as(c * x), s * x + c * z], dim=-1)


def _slab(o_local: Tensor, d_local: Tensor, half: Tensor, near: float) -> Tensor:
    """Entry distance of rays into boxes (slab test); inf where missed or behind ``near``. Broadcasts."""
    d_local = torch.where(d_local.abs() < 1e-12, torch.full_like(d_local, 1e-12), d_local)
    inv = 1.0 / d_local
    t1 = (-half - o_local) * inv
    t2 = (half - o_local) * inv
    t_near = torch.minimum(t1, t2).amax(dim=-1)
    t_far = torch.maximum(t1, t2).amin(dim=-1)
    hit = (t_far >= t_near) & (t_near > near)
    return torch.where(hit, t_near, torch.full_like(t_near, float("inf")))


def _finish_hits(
    origin: Tensor, directions: Tensor, boxes: Boxes, best_t: Tensor, best_index: Tensor
) -> BoxHits:
    """Local hit point, face axis and side for the winning box of every ray."""
    P = directions.shape[0]
    local = torch.zeros(P, 3)
    axis = torch.zeros(P, dtype=torch.int64)
    sign = torch.ones(P)
    found = torch.isfinite(best_t)
    if found.any():
        idx = best_index[found]
        point = origin + best_t[found, None] * directions[found]
        loc = _to_local((point - boxes.center[idx])[None], boxes.yaw[idx][None])[0]
        face = (loc.abs() / boxes.half[idx]).clamp_max(2.0).argmax(dim=-1)
        local[found] = loc
        axis[found] = face
        sign[found] = torch.sign(loc.gather(1, face[:, None])[:, 0])
    return BoxHits(t=best_t, index=best_index, local=local, axis=axis, sign=sign)


def intersect_boxes_dense(origin: Tensor, directions: Tensor, boxes: Boxes, near: float = 1e-3) -> BoxHits:
    """Reference slab test of every ray against every box (``M x P`` pairs, boxes in chunks).

    Exact but slow; :func:`intersect_boxes` gives the same hits testing only rays near each box.
    """
    P = directions.shape[0]
    best_t = torch.full((P,), float("inf"))
    best_index = torch.zeros(P, dtype=torch.int64)
    chunk = max(1, _CHUNK_ELEMENTS // max(P, 1))
    for start in range(0, len(boxes), chunk):
        sl = slice(start, start + chunk)
        yaw = boxes.yaw[sl, None]
        o_local = _to_local((origin - boxes.center[sl])[:, None, :], yaw)
        t = _slab(o_local, _to_local(directions[None], yaw), boxes.half[sl, None, :], near)
        chunk_t, chunk_index = t.min(dim=0)
        better = chunk_t < best_t
        best_t = torch.where(better, chunk_t, best_t)
        best_index = torch.where(better, chunk_index + start, best_index)
    return _finish_hits(origin, directions, boxes, best_t, best_index)


_CORNERS = torch.tensor([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])
_EDGES = torch.tensor(
    [[i, j] for i in range(8) for j in range(i + 1, 8) if (_CORNERS[i] != _CORNERS[j]).sum() == 1]
)


def _screen_bounds(boxes: Boxes, origin: Tensor, rotation: Tensor, K: Tensor, near: float = 0.05) -> Tensor:
    """Pixel bounding rectangles ``(M, 4)`` = (u_min, v_min, u_max, v_max) of the boxes' parts in front of
    the camera (the box is clipped at ``z = near``); rows are NaN-free, ``u_min > u_max`` when invisible."""
    c, s = torch.cos(boxes.yaw)[:, None], torch.sin(boxes.yaw)[:, None]
    local = _CORNERS[None] * boxes.half[:, None, :]  # (M, 8, 3)
    world = (
        torch.stack(
            [c * local[..., 0] + s * local[..., 2], local[..., 1], -s * local[..., 0] + c * local[..., 2]],
            dim=-1,
        )
        + boxes.center[:, None, :]
    )
    cam = (world - origin) @ rotation  # rows: R^T (p - o)
    a, b = cam[:, _EDGES[:, 0]], cam[:, _EDGES[:, 1]]
    za, zb = a[..., 2], b[..., 2]
    crossing = (za - near) * (zb - near) < 0
    w = ((near - za) / torch.where(crossing, zb - za, torch.ones_like(za)))[..., None]
    points = torch.cat([cam, a + w * (b - a)], dim=1)
    valid = torch.cat([cam[..., 2] >= near, crossing], dim=1)
    z = points[..., 2].clamp_min(near)
    u = K[0, 0] * points[..., 0] / z + K[0, 1] * points[..., 1] / z + K[0, 2]
    v = K[1, 1] * points[..., 1] / z + K[1, 2]
    inf = torch.full_like(u, float("inf"))
    return torch.stack(
        [
            torch.where(valid, u, inf).amin(1),
            torch.where(valid, v, inf).amin(1),
            torch.where(valid, u, -inf).amax(1),
            torch.where(valid, v, -inf).amax(1),
        ],
        dim=-1,
    )


def intersect_boxes(
    origin: Tensor,
    directions: Tensor,
    boxes: Boxes,
    rotation: Tensor,
    K: Tensor,
    size: tuple[int, int],
    near: float = 1e-3,
    tile: int = 8,
) -> BoxHits:
    """Nearest box hit for every pixel ray, testing each box only against the pixel tiles it covers.

    Each box (clipped at the camera plane) is projected to a pixel rectangle; the rectangle's
    ``tile x tile`` pixel tiles give (pixel, box) pairs that are slab-tested all at once and reduced
    per pixel with a scatter-min. ``directions`` are the road-frame rays ``(H*W, 3)`` in row-major
    pixel order, ``rotation`` the camera-to-road rotation (3, 3). Same result as
    :func:`intersect_boxes_dense`.
    """
    H, W = size
    P = directions.shape[0]
    best_t = torch.full((P,), float("inf"))
    best_index = torch.zeros(P, dtype=torch.int64)
    if len(boxes) == 0:
        return _finish_hits(origin, directions, boxes, best_t, best_index)
    bounds = _screen_bounds(boxes, origin, rotation, K)
    tiles_x, tiles_y = (W + tile - 1) // tile, (H + tile - 1) // tile
    inside = (bounds[:, 2] >= -1) & (bounds[:, 0] <= W) & (bounds[:, 3] >= -1) & (bounds[:, 1] <= H)
    inside &= torch.isfinite(bounds).all(dim=-1)
    safe = torch.where(inside[:, None], bounds, torch.zeros_like(bounds))
    tx0 = torch.floor((safe[:, 0] - 1) / tile).clamp(0, tiles_x - 1).long()
    ty0 = torch.floor((safe[:, 1] - 1) / tile).clamp(0, tiles_y - 1).long()
    tx1 = torch.floor((safe[:, 2] + 1) / tile).clamp(0, tiles_x - 1).long()
    ty1 = torch.floor((safe[:, 3] + 1) / tile).clamp(0, tiles_y - 1).long()
    span_x = tx1 - tx0 + 1
    counts = torch.where(inside, span_x * (ty1 - ty0 + 1), torch.zeros_like(tx0))
    box = torch.repeat_interleave(torch.arange(len(boxes)), counts)
    if box.numel() == 0:
        return _finish_hits(origin, directions, boxes, best_t, best_index)
    rank = torch.arange(box.numel()) - torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)
    tile_x = tx0[box] + rank % span_x[box]
    tile_y = ty0[box] + rank // span_x[box]
    offsets = torch.arange(tile)
    pu = (tile_x[:, None, None] * tile + offsets[None, None, :]).expand(-1, tile, tile).reshape(-1)
    pv = (tile_y[:, None, None] * tile + offsets[None, :, None]).expand(-1, tile, tile).reshape(-1)
    pair_box = box[:, None].expand(-1, tile * tile).reshape(-1)
    keep = (pu < W) & (pv < H)
    pixel, pair_box = (pv * W + pu)[keep], pair_box[keep]
    cos, sin = torch.cos(boxes.yaw), torch.sin(boxes.yaw)
    rel = origin - boxes.center
    o_local = torch.stack(
        [cos * rel[:, 0] - sin * rel[:, 2], rel[:, 1], sin * rel[:, 0] + cos * rel[:, 2]], -1
    )
    pair_t = torch.empty(pixel.shape[0])
    step = _CHUNK_ELEMENTS
    for start in range(0, pixel.shape[0], step):
        sl = slice(start, start + step)
        b, d = pair_box[sl], directions[pixel[sl]]
        c, s = cos[b], sin[b]
        d_local = torch.stack([c * d[:, 0] - s * d[:, 2], d[:, 1], s * d[:, 0] + c * d[:, 2]], dim=-1)
        pair_t[sl] = _slab(o_local[b], d_local, boxes.half[b], near)
    best_t.scatter_reduce_(0, pixel, pair_t, reduce="amin")
    winner = torch.isfinite(pair_t) & (pair_t == best_t[pixel])
    best_index.scatter_reduce_(0, pixel[winner], pair_box[winner], reduce="amax", include_self=False)
    return _finish_hits(origin, directions, boxes, best_t, best_index)


class RoadFrame:
    """Maps road-frame points to (arc length, lateral offset) against the path polyline.

    A coarse nearest sample (every 4 m) picks a window of 1 m segments that is then searched exactly
    (the window wraps around a closed path, whose arc lengths come back in ``[0, period]``). The
    result depends only on the point, never on the camera, so textures stay view-consistent. It also
    looks up the path's elevation (linear between the path samples) and the heading of the polyline.
    """

    def __init__(self, path: RoadPath, window: int = 5) -> None:
        stride = 4  # 0.25 m samples -> 1 m polyline
        self.points = torch.as_tensor(path.xz[::stride], dtype=torch.float32)
        self.s = torch.as_tensor(path.s[::stride], dtype=torch.float32)
        seg = self.points[1:] - self.points[:-1]
        self.length = seg.norm(dim=-1).clamp_min(1e-6)
        self.direction = seg / self.length[:, None]
        self.right = torch.stack([self.direction[:, 1], -self.direction[:, 0]], dim=-1)
        self.coarse_stride = 4
        self.coarse = self.points[:: self.coarse_stride]
        self.window = window
        # One table (segments, 7): start x, z, direction x, z, length, arc length at start, pad.
        self.table = torch.cat(
            [
                self.points[:-1],
                self.direction,
                self.length[:, None],
                self.s[:-1, None],
                torch.zeros(len(seg), 1),
            ],
            dim=1,
        )
        self.period = path.period
        self.has_elevation = path.elevation is not None
        elevation = path.elevation if path.elevation is not None else np.zeros(len(path.s))
        self.elevation = torch.as_tensor(elevation, dtype=torch.float32)
        self.elevation_s0 = float(path.s[0])
        self.elevation_slope = torch.as_tensor(np.diff(elevation) / PATH_STEP, dtype=torch.float32)
        self.max_grade = float(np.abs(np.diff(elevation)).max() / PATH_STEP) if len(elevation) > 1 else 0.0
        self.height_range = (float(elevation.min()), float(elevation.max()))

    def _sample(self, s: Tensor, count: int, spacing: float, start: float) -> tuple[Tensor, Tensor]:
        """Index (clamped to ``[0, count - 2]``) and fraction of arc lengths on a uniform grid."""
        x = (s - start) / spacing
        if self.period is not None:
            x = torch.remainder(x, (count - 1))
        x = x.clamp(0.0, float(count - 1))
        index = x.floor().long().clamp_max(count - 2)
        return index, x - index

    def height(self, s: Tensor) -> Tensor:
        """Road elevation [m, up positive] at arc lengths ``s`` (P,)."""
        index, frac = self._sample(s, len(self.elevation), PATH_STEP, self.elevation_s0)
        return self.elevation[index] + self.elevation_slope[index] * (frac * PATH_STEP)

    def grade(self, s: Tensor) -> Tensor:
        """Slope d(elevation)/ds (P,) of the interpolated elevation at ``s``."""
        index, _ = self._sample(s, len(self.elevation), PATH_STEP, self.elevation_s0)
        return self.elevation_slope[index]

    def tangent(self, s: Tensor) -> Tensor:
        """Unit forward direction ``(P, 2)`` in ``(x, z)`` of the 1 m polyline segment at ``s``."""
        index, _ = self._sample(s, len(self.points), float(self.s[1] - self.s[0]), float(self.s[0]))
        return self.direction[index]

    def coords(self, xz: Tensor) -> tuple[Tensor, Tensor]:
        """Arc length ``s`` and signed lateral offset (``+`` = right) of points ``(P, 2)``."""
        P = xz.shape[0]
        if P == 0:
            return xz[:, 0], xz[:, 0]
        nearest = torch.cdist(xz, self.coarse).argmin(dim=-1) * self.coarse_stride
        offsets = torch.arange(-self.window, self.window + 1)
        seg = nearest[:, None] + offsets[None]
        if self.period is not None:
            seg = torch.remainder(seg, self.table.shape[0])  # (P, w), wrapping around the circuit
        else:
            seg = seg.clamp(0, self.table.shape[0] - 1)  # (P, w)
        rows = self.table.index_select(0, seg.reshape(-1)).reshape(P, -1, 7)
        ax, az, dx, dz, length, s0 = (rows[..., k] for k in range(6))
        rx, rz = xz[:, 0:1] - ax, xz[:, 1:2] - az
        along = rx * dx + rz * dz
        clamped = torch.minimum(along.clamp_min(0.0), length)
        dist2 = (rx - clamped * dx).square() + (rz - clamped * dz).square()
        best = dist2.argmin(dim=-1, keepdim=True)
        lateral = rx * dz - rz * dx  # offset along right = (dz, -dx)
        return (s0 + along).gather(1, best)[:, 0], lateral.gather(1, best)[:, 0]


def _kerb_face(
    origin: Tensor,
    dirs: Tensor,
    road: RoadFrame,
    layout: RoadLayout,
    lo: Tensor,
    hi: Tensor,
    lat_lo: Tensor,
    lat_hi: Tensor,
    iterations: int,
) -> tuple[Tensor, Tensor, Tensor]:
    """Where rays ``(F, 3)`` cross a road edge between ray parameters ``lo`` (lateral ``lat_lo``, over the
    road) and ``hi`` (``lat_hi``, beyond an edge): ``t``, ``s`` and lateral of the kerb-face hits (F,).

    Bracketed search for lateral(t) = edge, alternating secant steps (lateral is nearly linear along a
    ray) with bisection steps (guaranteed shrinking).
    """

    def coords_at(tt: Tensor) -> tuple[Tensor, Tensor]:
        p = origin + tt[:, None] * dirs
        return road.coords(p[:, [0, 2]])

    f_lo, f_hi = lat_lo, lat_hi
    edge = torch.where(f_hi > layout.road_right, layout.road_right, layout.road_left)
    f_lo, f_hi = f_lo - edge, f_hi - edge
    for iteration in range(iterations):
        step = (f_lo / (f_lo - f_hi)).clamp(0.02, 0.98) if iteration % 2 == 0 else torch.full_like(f_lo, 0.5)
        mid = lo + (hi - lo) * torch.where(torch.isfinite(step), step, torch.full_like(step, 0.5))
        _, lat_mid = coords_at(mid)
        f_mid = lat_mid - edge
        same_side = torch.sign(f_mid) == torch.sign(f_lo)
        lo, f_lo = torch.where(same_side, mid, lo), torch.where(same_side, f_mid, f_lo)
        hi, f_hi = torch.where(same_side, hi, mid), torch.where(same_side, f_hi, f_mid)
    t_face = torch.where(f_lo.abs() < f_hi.abs(), lo, hi)
    s_face, lat_face = coords_at(t_face)
    return t_face, s_face, lat_face


@dataclass
class RoadHits:
    """Road-surface hits: ``t`` (P,) (inf = none), ``s``/``lateral`` (P,), ``kerb`` (P,) bool for hits on
    a kerb's vertical face, ``kerb_side`` (P,) +-1 (which road edge), ``point`` (P, 3)."""

    t: Tensor
    s: Tensor
    lateral: Tensor
    kerb: Tensor
    kerb_side: Tensor
    point: Tensor


def intersect_road(
    origin: Tensor,
    directions: Tensor,
    road: RoadFrame,
    layout: RoadLayout,
    ground_y: float,
    iterations: int = 7,
    limit: Tensor | None = None,
) -> RoadHits:
    """Hit the road (at ``ground_y``), the raised sidewalks/verges and the kerb faces between them.

    A ray first meets the raised plane (``ground_y - kerb_height``): if the point lies off the road it
    is a sidewalk hit. Otherwise it continues to the road plane: if that point is on the road it is a
    road hit, else the ray entered a kerb face in between, located by a bracketed secant search.
    Rays whose raised-plane distance is beyond ``limit`` (P,) (e.g. a nearer box hit) are skipped.
    """
    P = directions.shape[0]
    t = torch.full((P,), float("inf"))
    s = torch.zeros(P)
    lateral = torch.zeros(P)
    kerb = torch.zeros(P, dtype=torch.bool)
    kerb_side = torch.zeros(P)
    down = directions[:, 1] > 1e-9
    dy = directions[:, 1].clamp_min(1e-9)
    t_top = (ground_y - layout.kerb_height - origin[1]) / dy
    t_road = (ground_y - origin[1]) / dy

    def on_road(lat: Tensor) -> Tensor:
        return (lat >= layout.road_left) & (lat <= layout.road_right)

    def coords_at(tt: Tensor, dirs: Tensor) -> tuple[Tensor, Tensor]:
        p = origin + tt[:, None] * dirs
        return road.coords(p[:, [0, 2]])

    if limit is not None:
        down &= t_top < limit
    idx = torch.nonzero(down)[:, 0]
    s_low, lat_low = coords_at(t_road[idx], directions[idx])
    # The raised-plane point is within `shift` (horizontally) of the road-plane point and the lateral
    # offset is 1-Lipschitz, so road points farther than `shift` from both edges need no second query.
    shift = (t_road - t_top)[idx] * directions[idx][:, [0, 2]].norm(dim=-1)
    margin = torch.minimum(lat_low - layout.road_left, layout.road_right - lat_low)
    check = margin <= shift
    top = idx[check]
    s_top, lat_top = coords_at(t_top[top], directions[top])
    top_hit = ~on_road(lat_top)
    sel = top[top_hit]
    t[sel], s[sel], lateral[sel] = t_top[sel], s_top[top_hit], lat_top[top_hit]
    lower = torch.zeros_like(check)
    lower[check] = ~top_hit
    lower |= ~check
    road_hit = lower & on_road(lat_low)
    sel = idx[road_hit]
    t[sel], s[sel], lateral[sel] = t_road[sel], s_low[road_hit], lat_low[road_hit]
    face_mask = lower & ~on_road(lat_low)
    face = idx[face_mask]
    if face.numel():
        lat_top_all = torch.zeros_like(lat_low)
        lat_top_all[check] = lat_top
        t_face, s_face, lat_face = _kerb_face(
            origin,
            directions[face],
            road,
            layout,
            t_top[face],
            t_road[face],
            lat_top_all[face_mask],
            lat_low[face_mask],
            iterations,
        )
        t[face], s[face], lateral[face] = t_face, s_face, lat_face
        kerb[face] = True
        kerb_side[face] = torch.where(lat_low[face_mask] > 0, 1.0, -1.0)
    point = origin + torch.where(torch.isfinite(t), t, torch.zeros_like(t))[:, None] * directions
    return RoadHits(t=t, s=s, lateral=lateral, kerb=kerb, kerb_side=kerb_side, point=point)
