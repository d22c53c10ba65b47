"""Geometry and kinematics used by every service (pure numpy, vectorised).

Conventions: arrays of points have shape ``(..., T, 2)`` with time on axis -2; angles in
radians; every derivative takes the real sample spacing ``dt_s`` (waypoints are 0.5 s apart:
differentiating them as if they were 0.1 s apart scales jerk by 125x).
"""

from __future__ import annotations

import numpy as np


# ----------------------------------------------------------------------------- derivatives
def finite_diff(values: np.ndarray, dt_s: float, order: int = 1) -> np.ndarray:
    """``order``-th forward difference along axis -2 (time), divided by ``dt_s**order``.

    ``values`` (..., T, D) -> (..., T - order, D).
    """
    if dt_s <= 0:
        raise ValueError(f"dt_s must be positive, got {dt_s}")
    return np.diff(values, n=order, axis=-2) / dt_s**order


def gradient(values: np.ndarray, dt_s: float) -> np.ndarray:
    """Central differences (second-order one-sided at the ends) along axis -2; shape kept."""
    if values.shape[-2] < 2:
        return np.zeros_like(values)
    return np.gradient(values, dt_s, axis=-2, edge_order=2 if values.shape[-2] >= 3 else 1)


def with_origin(points: np.ndarray) -> np.ndarray:
    """Prepend the ego-frame origin (the vehicle's current position) to each trajectory.

    (..., T, 2) -> (..., T + 1, 2)
    """
    origin = np.zeros(points.shape[:-2] + (1, 2), dtype=points.dtype)
    return np.concatenate([origin, points], axis=-2)


def segment_headings(points: np.ndarray) -> np.ndarray:
    """Heading of each segment, (..., T, 2) -> (..., T - 1)."""
    seg = np.diff(points, axis=-2)
    return np.arctan2(seg[..., 1], seg[..., 0])


def speeds(points: np.ndarray, dt_s: float) -> np.ndarray:
    """Segment speeds |Δp|/dt, (..., T, 2) -> (..., T - 1)."""
    return np.linalg.norm(finite_diff(points, dt_s), axis=-1)


def curvature(points: np.ndarray, dt_s: float, eps: float = 1e-6) -> np.ndarray:
    """Signed curvature κ = (x'y'' − y'x'') / |v|³ at each sample, (..., T, 2) -> (..., T)."""
    vel = gradient(points, dt_s)
    acc = gradient(vel, dt_s)
    cross = vel[..., 0] * acc[..., 1] - vel[..., 1] * acc[..., 0]
    speed = np.linalg.norm(vel, axis=-1)
    return np.where(speed > eps, cross / np.maximum(speed, eps) ** 3, 0.0)


def centripetal_accel(points: np.ndarray, dt_s: float, eps: float = 1e-6) -> np.ndarray:
    """a_c = v²κ = (x'y'' − y'x'') / |v| at each sample, (..., T, 2) -> (..., T)."""
    vel = gradient(points, dt_s)
    acc = gradient(vel, dt_s)
    cross = vel[..., 0] * acc[..., 1] - vel[..., 1] * acc[..., 0]
    speed = np.linalg.norm(vel, axis=-1)
    return np.where(speed > eps, cross / np.maximum(speed, eps), 0.0)


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap to [-π, π)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


# ----------------------------------------------------------------------------- frames
def rotation(heading_rad: float) -> np.ndarray:
    """2x2 matrix rotating ego-frame vectors into the world frame."""
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    return np.array([[c, -s], [s, c]])


def world_to_ego(points: np.ndarray, origin_xy: np.ndarray, heading_rad: float) -> np.ndarray:
    """World points (..., 2) to the ego frame at ``origin_xy`` / ``heading_rad``."""
    return (np.asarray(points, dtype=float) - np.asarray(origin_xy, dtype=float)) @ rotation(
        heading_rad
    )


def ego_to_world(points: np.ndarray, origin_xy: np.ndarray, heading_rad: float) -> np.ndarray:
    """Ego-frame points (..., 2) to the world frame."""
    return np.asarray(points, dtype=float) @ rotation(heading_rad).T + np.asarray(
        origin_xy, dtype=float
    )


# ----------------------------------------------------------------------------- lanes
def project_to_polyline(
    points: np.ndarray, polyline: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Frenet coordinates of ``points`` (..., 2) against ``polyline`` (M, 2).

    Returns (s, l): arc length along the polyline of the nearest point (extrapolated
    linearly before the first and after the last segment) and the signed lateral offset
    (positive on the +90° side of the polyline's direction).
    """
    s, lateral, _ = project_to_polyline_with_tangent(points, polyline)
    return s, lateral


def project_to_polyline_with_tangent(
    points: np.ndarray, polyline: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`project_to_polyline` plus the unit direction (..., 2) of the nearest segment (the
    polyline's direction at the projection), which the projection finds anyway."""
    poly = np.asarray(polyline, dtype=float)
    if poly.ndim != 2 or poly.shape[0] < 2:
        raise ValueError("polyline must have shape (M >= 2, 2)")
    pts = np.asarray(points, dtype=float)
    flat = pts.reshape(-1, 2)
    a = poly[:-1]  # (S, 2)
    seg = poly[1:] - a
    seg_len = np.linalg.norm(seg, axis=-1)
    seg_len = np.maximum(seg_len, 1e-9)
    unit = seg / seg_len[:, None]
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    rel = flat[:, None, :] - a[None, :, :]  # (P, S, 2)
    along = np.einsum("psk,sk->ps", rel, unit)  # (P, S)
    n_seg = len(seg_len)
    lo = np.zeros(n_seg)
    hi = seg_len.copy()
    lo[0] = -np.inf  # extrapolate before the start
    hi[-1] = np.inf  # and after the end
    t = np.clip(along, lo, hi)
    nearest = a[None] + t[..., None] * unit[None]
    dist = np.linalg.norm(flat[:, None, :] - nearest, axis=-1)
    best = np.argmin(dist, axis=1)
    idx = np.arange(flat.shape[0])
    t_best = t[idx, best]
    rel_best = rel[idx, best]
    u = unit[best]
    lateral = u[:, 0] * rel_best[:, 1] - u[:, 1] * rel_best[:, 0]
    s = cum[best] + t_best
    shape = pts.shape[:-1]
    return s.reshape(shape), lateral.reshape(shape), u.reshape(shape + (2,))


def _stack_polylines(polylines: list) -> np.ndarray:
    """Polylines (each (M_i, 2)) as one (L, max M_i, 2) array, the shorter ones padded by repeating
    their last point (zero-length segments: they add no nearer point)."""
    polys = [np.asarray(q, dtype=float) for q in polylines]
    m = max(len(q) for q in polys)
    return np.stack([np.concatenate([q, np.repeat(q[-1:], m - len(q), axis=0)]) for q in polys])


def project_to_polylines_with_tangent(
    points: np.ndarray, polylines: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`project_to_polyline_with_tangent` against several polylines in one vectorised pass:
    s and l (L, ...), unit direction (L, ..., 2), one row per polyline.

    Shorter polylines are padded (:func:`_stack_polylines`); the padding's segments are never the
    nearest, and each polyline extrapolates past its own last real segment, so every row equals
    the single-polyline projection, except where two segments are equally near (the nearest point
    is a vertex): s is the same, l and the direction may come from the other segment.
    """
    if not polylines:
        raise ValueError("need at least one polyline")
    polys = [np.asarray(q, dtype=float) for q in polylines]
    if any(q.ndim != 2 or q.shape[0] < 2 or q.shape[1] != 2 for q in polys):
        raise ValueError("each polyline must have shape (M >= 2, 2)")
    pts = np.asarray(points, dtype=float)
    flat = pts.reshape(-1, 2)  # (P, 2)
    n_seg = np.array([len(q) - 1 for q in polys])  # (L,)
    m = int(n_seg.max()) + 1
    poly = _stack_polylines(polys)  # (L, M, 2)
    a = poly[:, :-1]  # (L, S, 2)
    seg = poly[:, 1:] - a
    seg_len = np.maximum(np.linalg.norm(seg, axis=-1), 1e-9)  # (L, S)
    unit = seg / seg_len[..., None]
    cum = np.concatenate([np.zeros((len(polys), 1)), np.cumsum(seg_len, axis=1)], axis=1)  # (L, S + 1)
    rows = np.arange(len(polys))
    lo = np.zeros_like(seg_len)
    hi = seg_len.copy()
    lo[:, 0] = -np.inf  # extrapolate before the start
    hi[rows, n_seg - 1] = np.inf  # and after each polyline's own end
    rel = flat[None, :, None, :] - a[:, None, :, :]  # (L, P, S, 2)
    t = np.clip(np.einsum("lpsk,lsk->lps", rel, unit), lo[:, None, :], hi[:, None, :])
    diff = rel - t[..., None] * unit[:, None, :, :]
    dist = np.einsum("lpsk,lpsk->lps", diff, diff)  # squared: the same nearest segment
    padding = np.arange(m - 1)[None, :] >= n_seg[:, None]  # (L, S)
    best = np.where(padding[:, None, :], np.inf, dist).argmin(axis=-1)  # (L, P)
    t_best = np.take_along_axis(t, best[..., None], axis=-1)[..., 0]
    rel_best = np.take_along_axis(rel, best[..., None, None], axis=2)[:, :, 0]  # (L, P, 2)
    u = unit[rows[:, None], best]  # (L, P, 2)
    lateral = u[..., 0] * rel_best[..., 1] - u[..., 1] * rel_best[..., 0]
    s = cum[rows[:, None], best] + t_best
    shape = (len(polys),) + pts.shape[:-1]
    return s.reshape(shape), lateral.reshape(shape), u.reshape(shape + (2,))


#: :func:`drop_straight_points`: an interior point is dropped when the polyline turns there by less
#: than this (rad). Straight lanes come sampled every few metres; dropping their interior points
#: leaves the same line (every projection, distance and tangent equal to rounding) and divides
#: the cost of the scorer's lane geometry, which scales with the segment count, by ~20.
STRAIGHT_TURN_RAD = 1e-9


def drop_straight_points(polylines: list, max_turn_rad: float = STRAIGHT_TURN_RAD) -> list[np.ndarray]:
    """The polylines (each (M, 2), arrays or point lists) as arrays without their repeated points
    and without the interior points where they turn by less than ``max_turn_rad``.

    Ends are kept; a polyline left with fewer than two points comes back as it was. All
    polylines in one vectorised pass (this runs every planning cycle).
    """
    if not len(polylines):
        return []
    counts = np.array([len(q) for q in polylines])
    # one concatenate: a scene's lanes arrive as (M, 2) arrays, and walking their rows in Python
    # would run every planning cycle
    pts = np.concatenate([np.asarray(q, dtype=float).reshape(-1, 2) for q in polylines])
    lane = np.repeat(np.arange(len(counts)), counts)
    first = np.ones(len(pts), dtype=bool)
    first[1:] = lane[1:] != lane[:-1]
    moved = np.ones(len(pts), dtype=bool)
    moved[1:] = np.abs(np.diff(pts, axis=0)).max(axis=1) > 1e-9
    keep = first | moved  # a point equal to its predecessor adds nothing
    pts, lane, first = pts[keep], lane[keep], first[keep]
    last = np.ones(len(pts), dtype=bool)
    last[:-1] = lane[1:] != lane[:-1]
    seg = np.diff(pts, axis=0)
    unit = seg / np.maximum(np.linalg.norm(seg, axis=1), 1e-12)[:, None]
    u_in, u_out = unit[:-1], unit[1:]  # around points 1 .. n-2
    straight = np.zeros(len(pts), dtype=bool)
    straight[1:-1] = (np.abs(u_in[:, 0] * u_out[:, 1] - u_in[:, 1] * u_out[:, 0]) <= max_turn_rad) \
        & (np.einsum("ik,ik->i", u_in, u_out) > 0)
    keep = first | last | ~straight
    out = np.split(pts[keep], np.cumsum(np.bincount(lane[keep], minlength=len(counts)))[:-1])
    return [o if len(o) >= 2 else np.asarray(q, dtype=float) for o, q in zip(out, polylines)]


def point_along_polyline(polyline: np.ndarray, s_m: float) -> np.ndarray:
    """The point at arc length ``s_m`` (clamped to the polyline)."""
    poly = np.asarray(polyline, dtype=float)
    seg_len = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    s = float(np.clip(s_m, 0.0, cum[-1]))
    return np.array([np.interp(s, cum, poly[:, 0]), np.interp(s, cum, poly[:, 1])])


def frenet_to_xy(polyline: np.ndarray, s: np.ndarray, l: np.ndarray) -> np.ndarray:
    """Points at arc length ``s`` and offset ``l`` (+90° side) from ``polyline`` (M, 2); any
    shape → (..., 2). Beyond the polyline's ends the first / last segment is extended straight."""
    seg = np.diff(polyline, axis=0)
    seg_len = np.maximum(np.linalg.norm(seg, axis=1), 1e-9)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg_len) - 1)
    unit = seg[idx] / seg_len[idx][..., None]
    base = polyline[idx] + unit * (s - cum[idx])[..., None]
    normal = np.stack([-unit[..., 1], unit[..., 0]], axis=-1)
    return base + normal * l[..., None]


def polyline_tangent(polyline: np.ndarray, s_m: np.ndarray) -> np.ndarray:
    """Unit direction (..., 2) of ``polyline`` (M, 2) at arc lengths ``s_m`` (...): that of the
    segment holding each one (the first / last segment beyond the ends)."""
    poly = np.asarray(polyline, dtype=float)
    seg = np.diff(poly, axis=0)
    seg_len = np.maximum(np.linalg.norm(seg, axis=1), 1e-9)
    cum = np.cumsum(seg_len)
    idx = np.clip(np.searchsorted(cum, np.asarray(s_m, dtype=float)), 0, len(seg) - 1)
    return (seg / seg_len[:, None])[idx]


# ----------------------------------------------------------------------------- boxes
def box_corners(
    center: np.ndarray, heading_rad: np.ndarray, length_m: np.ndarray, width_m: np.ndarray
) -> np.ndarray:
    """Corners of oriented boxes: centre (..., 2), heading (...), sizes (...) -> (..., 4, 2)."""
    center = np.asarray(center, dtype=float)
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    hl = np.asarray(length_m, dtype=float) / 2
    hw = np.asarray(width_m, dtype=float) / 2
    signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=float)  # (4, 2)
    lx = signs[:, 0] * hl[..., None]  # (..., 4)
    ly = signs[:, 1] * hw[..., None]
    x = center[..., 0, None] + lx * c[..., None] - ly * s[..., None]
    y = center[..., 1, None] + lx * s[..., None] + ly * c[..., None]
    return np.stack([x, y], axis=-1)


def boxes_overlap(corners_a: np.ndarray, corners_b: np.ndarray) -> np.ndarray:
    """Separating-axis test for oriented rectangles, broadcast over leading dims.

    corners_a (..., 4, 2), corners_b (..., 4, 2) -> bool (...). Touching counts as overlap.
    """
    a = np.asarray(corners_a, dtype=float)
    b = np.asarray(corners_b, dtype=float)
    a, b = np.broadcast_arrays(a, b)
    overlap = np.ones(a.shape[:-2], dtype=bool)
    for poly in (a, b):
        for k in range(2):  # a rectangle has two distinct edge normals
            edge = poly[..., k + 1, :] - poly[..., k, :]
            axis = np.stack([-edge[..., 1], edge[..., 0]], axis=-1)  # (..., 2)
            pa = np.einsum("...ck,...k->...c", a, axis)
            pb = np.einsum("...ck,...k->...c", b, axis)
            separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
            overlap &= ~separated
    return overlap


def oriented_boxes_overlap(center_a: np.ndarray, heading_a: np.ndarray, length_a: np.ndarray,
                           width_a: np.ndarray, center_b: np.ndarray, heading_b: np.ndarray,
                           length_b: np.ndarray, width_b: np.ndarray) -> np.ndarray:
    """:func:`boxes_overlap` of the boxes :func:`box_corners` would build, straight from centre
    (..., 2), heading and size (...), all broadcast together -> bool (...).

    The separating-axis test on the four box axes in closed form: along axis ``u`` the boxes are
    apart when |(c_b − c_a)·u| exceeds the sum of their half-extents projected on ``u``, and a
    rectangle's projection on the other's axes needs only |cos| and |sin| of the heading
    difference. A dozen element-wise operations, no corners and no gathering (the scorer tests
    every candidate waypoint against every agent each cycle). Touching counts as overlap.
    """
    ca, cb = np.asarray(center_a, dtype=float), np.asarray(center_b, dtype=float)
    dx, dy = cb[..., 0] - ca[..., 0], cb[..., 1] - ca[..., 1]
    cos_a, sin_a = np.cos(heading_a), np.sin(heading_a)
    cos_b, sin_b = np.cos(heading_b), np.sin(heading_b)
    c = np.abs(cos_a * cos_b + sin_a * sin_b)  # |cos(heading_b − heading_a)|
    s = np.abs(cos_a * sin_b - sin_a * cos_b)  # |sin(…)|
    la, wa = np.asarray(length_a, dtype=float) / 2, np.asarray(width_a, dtype=float) / 2
    lb, wb = np.asarray(length_b, dtype=float) / 2, np.asarray(width_b, dtype=float) / 2
    apart = np.abs(dx * cos_a + dy * sin_a) > la + lb * c + wb * s  # along a's length
    apart |= np.abs(dy * cos_a - dx * sin_a) > wa + lb * s + wb * c  # along a's width
    apart |= np.abs(dx * cos_b + dy * sin_b) > lb + la * c + wa * s  # along b's length
    apart |= np.abs(dy * cos_b - dx * sin_b) > wb + la * s + wa * c  # along b's width
    return ~apart


def distance_to_polyline(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Euclidean distance from ``points`` (..., 2) to the polyline (M, 2), NOT extrapolated."""
    poly = np.asarray(polyline, dtype=float)
    pts = np.asarray(points, dtype=float)
    flat = pts.reshape(-1, 2)
    a = poly[:-1]
    seg = poly[1:] - a
    seg_len2 = np.maximum(np.einsum("sk,sk->s", seg, seg), 1e-12)
    rel = flat[:, None, :] - a[None]
    t = np.clip(np.einsum("psk,sk->ps", rel, seg) / seg_len2, 0.0, 1.0)
    nearest = a[None] + t[..., None] * seg[None]
    return np.linalg.norm(flat[:, None, :] - nearest, axis=-1).min(axis=1).reshape(pts.shape[:-1])


def distance_to_polylines(points: np.ndarray, polylines: list[np.ndarray]) -> np.ndarray:
    """:func:`distance_to_polyline` for several polylines at once: (L, ...) distances.

    Shorter polylines are padded (:func:`_stack_polylines`), so all are evaluated in one
    vectorised pass.
    """
    if not polylines:
        raise ValueError("need at least one polyline")
    pts = np.asarray(points, dtype=float)
    flat = pts.reshape(-1, 2)  # (P, 2)
    poly = _stack_polylines(polylines)  # (L, M, 2)
    a = poly[:, :-1]  # (L, S, 2)
    seg = poly[:, 1:] - a
    seg_len2 = np.maximum(np.einsum("lsk,lsk->ls", seg, seg), 1e-12)
    rel = flat[None, :, None, :] - a[:, None, :, :]  # (L, P, S, 2)
    t = np.clip(np.einsum("lpsk,lsk->lps", rel, seg) / seg_len2[:, None, :], 0.0, 1.0)
    diff = rel - t[..., None] * seg[:, None, :, :]
    dist = np.sqrt(np.einsum("lpsk,lpsk->lps", diff, diff)).min(axis=-1)  # (L, P)
    return dist.reshape((len(polylines),) + pts.shape[:-1])
