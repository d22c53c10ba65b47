"""Fixed trajectory set (FTS): the paper's ablation and our first working planner.

Eight candidates, built in the ego lane's Frenet frame and returned in the ego frame:
keep lane at five speed profiles (hold, accelerate, ease off, brake, emergency brake), a
change to the left lane at two speed profiles and to the right lane at one. A candidate towards a lane that does
not exist leaves the road, and the scorer flags it (C_coll = 1).
"""

from __future__ import annotations

import numpy as np

from services.common import geometry as geo
from services.planner.scorer import DT_S, ScoringContext

HORIZON = 6  # waypoints at 0.5 s … 3 s

#: (name, lateral target in lane widths, acceleration m/s²)
PROFILES: tuple[tuple[str, int, float], ...] = (
    ("keep", 0, 0.0),
    ("keep_accel", 0, 1.5),
    ("keep_ease", 0, -1.5),
    ("keep_brake", 0, -4.0),
    ("emergency", 0, -7.0),
    ("left", -1, 0.0),
    ("left_accel", -1, 1.0),
    ("right", 1, 0.0),
)
NAMES: tuple[str, ...] = tuple(p[0] for p in PROFILES)
#: The braking members, appended to every learned candidate set (DESIGN: keep an emergency-braking
#: candidate in every set) so that the scorer always has a way out when the model proposes none:
#: graded, so that the cheapest one that is free is taken (easing off at -1.5 m/s² where that is
#: enough, rather than a -4 m/s² stop whose jerk breaks the comfort bounds).
SAFETY_PROFILES: tuple[tuple[str, int, float], ...] = tuple(
    p for p in PROFILES if p[0] in ("keep_ease", "keep_brake", "emergency")
)


def ego_lane_width(scene) -> float:
    """Width of the ego's lane (m); 4 m when the scene carries no lane geometry."""
    return scene.lanes[scene.ego_lane].width_m if scene.lanes else 4.0


def quintic_lateral(
    l0: float, dl0: float, l_target: float, duration_s: float, t: np.ndarray
) -> np.ndarray:
    """l(t) from (l0, l̇0, l̈=0) to (l_target, 0, 0) at ``duration_s``; constant after."""
    T = duration_s
    # l(t) = l0 + dl0 t + c3 t³ + c4 t⁴ + c5 t⁵ with the end conditions above
    A = np.array([[T**3, T**4, T**5], [3 * T**2, 4 * T**3, 5 * T**4], [6 * T, 12 * T**2, 20 * T**3]])
    b = np.array([l_target - l0 - dl0 * T, -dl0, 0.0])
    c3, c4, c5 = np.linalg.solve(A, b)
    tc = np.minimum(t, T)
    return l0 + dl0 * tc + c3 * tc**3 + c4 * tc**4 + c5 * tc**5


def frenet_to_ego(reference: np.ndarray, s: np.ndarray, l: np.ndarray) -> np.ndarray:
    """Points at arc length ``s`` and offset ``l`` from ``reference`` (M, 2); any shape → (..., 2).

    Beyond the reference's ends the last segment is extended straight.
    """
    seg = np.diff(reference, axis=0)
    seg_len = np.maximum(np.linalg.norm(seg, axis=1), 1e-9)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg_len) - 1)
    unit = seg[idx] / seg_len[idx][..., None]
    base = reference[idx] + unit * (s - cum[idx])[..., None]
    normal = np.stack([-unit[..., 1], unit[..., 0]], axis=-1)
    return base + normal * l[..., None]


def propose(
    ctx: ScoringContext,
    speed_mps: float,
    lane_width_m: float = 4.0,
    lane_change_s: float = 4.0,
    dt_s: float = DT_S,
    profiles: tuple[tuple[str, int, float], ...] = PROFILES,
) -> np.ndarray:
    """One candidate per profile (default the 8 FTS ones), (len(profiles), HORIZON, 2) ego frame, m.

    All profiles at once: one projection of the ego onto the reference, one quintic per distinct
    lane shift, one Frenet-to-ego conversion (this runs every cycle, also for the fallbacks).
    """
    t = dt_s * np.arange(1, HORIZON + 1)  # (T,)
    # the ego (origin) and a point 1 m ahead of it along its heading, projected together: the
    # lane's direction at the projection gives the relative heading, hence the lateral velocity
    (s0, _), (l0, l1) = geo.project_to_polyline(np.array([[0.0, 0.0], [1.0, 0.0]]), ctx.reference)
    s0, l0 = float(s0), float(l0)
    dl0 = float(l1 - l0) * speed_mps  # (dl per metre of ego travel) × speed
    shifts = np.array([p[1] for p in profiles], dtype=float)  # (P,)
    accel = np.array([p[2] for p in profiles], dtype=float)  # (P,)
    # speed profiles, clipped at standstill and (accelerating ones) at the top speed; distance =
    # integral of the clipped speed profile (exact for piecewise-linear v)
    v_cap = np.where(accel > 0, max(ctx.speed_max_mps, speed_mps), np.inf)
    v = np.clip(speed_mps + accel[:, None] * t[None, :], 0.0, v_cap[:, None])  # (P, T)
    v_all = np.concatenate([np.full((len(profiles), 1), speed_mps), v], axis=1)
    s = s0 + np.cumsum(0.5 * (v_all[:, 1:] + v_all[:, :-1]) * dt_s, axis=1)  # (P, T)
    unique, which = np.unique(shifts, return_inverse=True)
    lateral = np.stack([quintic_lateral(l0, dl0, u * lane_width_m, lane_change_s, t) for u in unique])
    return frenet_to_ego(ctx.reference, s, lateral[which.reshape(-1)])
