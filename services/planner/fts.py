"""Fixed trajectory set (FTS): the paper's ablation and our first working planner.

Eight candidates, built in the ego lane's Frenet frame and returned in the ego frame:
keep lane at five speed profiles (hold, accelerate, ease off, brake, emergency brake), a
change to the left lane at two speed profiles and to the right lane at one. A candidate towards a lane that does
not exist leaves the road, and the scorer flags it (C_coll = 1).
"""

from __future__ import annotations

import numpy as np

from services.common import geometry as geo
from services.planner import mobil
from services.planner.context import DT_S, ScoringContext
from services.planner.tracker import ACCEL_RANGE_MPS2

HORIZON = 6  # waypoints at 0.5 s … 3 s

#: (name, lateral target in lane widths, acceleration m/s²)
PROFILES: tuple[tuple[str, int, float], ...] = (
    ("keep", 0, 0.0),
    ("keep_accel", 0, 1.5),
    ("keep_ease", 0, -1.5),
    ("keep_brake", 0, -4.0),
    ("emergency", 0, ACCEL_RANGE_MPS2[0]),
    ("left", -1, 0.0),
    ("left_accel", -1, 1.0),
    ("right", 1, 0.0),
)
NAMES: tuple[str, ...] = tuple(p[0] for p in PROFILES)
#: The braking members, appended to every learned candidate set (DESIGN: keep an emergency-braking
#: candidate in every set) so that the scorer always has a way out when the model proposes none:
#: graded, so that the cheapest one that is free is taken (easing off at -1.5 m/s² where that is
#: enough, rather than a -4 m/s² stop whose jerk breaks the comfort bounds). The emergency member
#: brakes as hard as the sim lets a car (``tracker.ACCEL_RANGE_MPS2``): a spawn close behind a
#: braking car is cleared at the sim's limit and not a step short of it (docs/design/scorer.md,
#: "Braking fallbacks").
SAFETY_PROFILES: tuple[tuple[str, int, float], ...] = tuple(
    p for p in PROFILES if p[0] in ("keep_ease", "keep_brake", "emergency")
)

#: The start member, added to a learned set's own candidates while the ego is below
#: ``START_BELOW_MPS`` and IDM (``mobil``), behind the leader of the ego's lane, would drive off at
#: ``START_MIN_ACCEL_MPS2`` or more: lane keeping at IDM's acceleration, at most
#: ``START_ACCEL_MAX_MPS2``. The learned planner, trained on an expert that seldom stops, plans
#: a crawl from a standstill even with its lane free, and nothing else in the base scorer offers a
#: start (docs/design/scorer.md, "Starting from a standstill").
#: It is an own candidate: the hard rule and the costs decide whether it is taken.
START_BELOW_MPS = 5.0
START_MIN_ACCEL_MPS2 = 0.5
START_ACCEL_MAX_MPS2 = 1.5

#: The escape members, appended to a learned set before the braking ones: a change to either
#: neighbouring lane while speeding up. The scorer takes one only when it is collision-free and
#: MOBIL wants that lane change (``scorer.escapes_wanted``, ``mobil``): the learned planner,
#: imitating an expert that changes lanes early, otherwise brakes to a stop behind a blocked lane
#: and stays there with a free lane beside it (docs/design/scorer.md, "Escapes").
ESCAPE_PROFILES: tuple[tuple[str, int, float], ...] = (("escape_left", -1, 1.0), ("escape_right", 1, 1.0))
#: An escape's lateral move is laid out over road distance, not time: over
#: ``ESCAPE_CHANGE_DISTANCE_M`` or ``ESCAPE_CHANGE_S`` of travel at the current speed, whichever is
#: longer. A 4 m shift over 15 m of road bends the path no tighter than a 10 m radius (the car
#: turns on 5 m), so from standstill it is a creep forwards and sideways, not a slide, and at
#: 6 m/s it still leaves a blocked lane before reaching a stopped car 17 m ahead. A time profile
#: (FTS's) does most of its sideways move in the first metres when starting slowly, inside the
#: turning circle. At speed the change takes 3 s, quicker than FTS's 4 s: it leaves a blocked lane
#: before the collision margin reaches the car ahead in it.
ESCAPE_CHANGE_S = 3.0
ESCAPE_CHANGE_DISTANCE_M = 15.0
LANE_CHANGE_S = 4.0


def escape_change_distance_m(speed_mps: float) -> float:
    """Road distance of an escape's lane change at ``speed_mps`` (see ``ESCAPE_CHANGE_DISTANCE_M``)."""
    return max(ESCAPE_CHANGE_DISTANCE_M, max(speed_mps, 0.0) * ESCAPE_CHANGE_S)


def ego_lane_width(scene) -> float:
    """Width of the ego's lane (m); 4 m when the scene carries no lane geometry."""
    return scene.lanes[scene.ego_lane].width_m if scene.lanes else 4.0


def quintic_lateral(
    l0: float, dl0: float, l_target: float, duration_s: float, t: np.ndarray
) -> np.ndarray:
    """l(t) from (l0, l̇0, l̈=0) to (l_target, 0, 0) at ``duration_s``; constant after. (Any
    parameter will do for t: the escapes pass road distance, with dl0 per metre.)"""
    T = duration_s
    # l(t) = l0 + dl0 t + c3 t³ + c4 t⁴ + c5 t⁵ with the end conditions above
    A = np.array([[T**3, T**4, T**5], [3 * T**2, 4 * T**3, 5 * T**4], [6 * T, 12 * T**2, 20 * T**3]])
    b = np.array([l_target - l0 - dl0 * T, -dl0, 0.0])
    c3, c4, c5 = np.linalg.solve(A, b)
    tc = np.minimum(t, T)
    return l0 + dl0 * tc + c3 * tc**3 + c4 * tc**4 + c5 * tc**5


def _frenet_start(ctx: ScoringContext) -> tuple[float, float, float]:
    """The ego's arc length and offset on the reference, and its offset's change per metre of
    travel (from its heading relative to the lane)."""
    # the ego (origin) and a point 1 m ahead of it along its heading, projected together: the
    # lane's direction at the projection gives the relative heading
    (s0, _), (l0, l1) = geo.project_to_polyline(np.array([[0.0, 0.0], [1.0, 0.0]]), ctx.reference)
    return float(s0), float(l0), float(l1 - l0)


def _arc_lengths(ctx: ScoringContext, s0: float, speed_mps: float, accel: np.ndarray, t: np.ndarray,
                 dt_s: float) -> np.ndarray:
    """Arc lengths (P, T) at ``t`` of speed profiles at constant ``accel`` (P,), clipped at
    standstill and (accelerating ones) at the top speed: the integral of the clipped profile
    (exact for piecewise-linear v)."""
    v_cap = np.where(accel > 0, max(ctx.speed_max_mps, speed_mps), np.inf)
    v = np.clip(speed_mps + accel[:, None] * t[None, :], 0.0, v_cap[:, None])  # (P, T)
    v_all = np.concatenate([np.full((len(accel), 1), speed_mps), v], axis=1)
    return s0 + np.cumsum(0.5 * (v_all[:, 1:] + v_all[:, :-1]) * dt_s, axis=1)


def propose(
    ctx: ScoringContext,
    speed_mps: float,
    lane_width_m: float = 4.0,
    lane_change_s: float = LANE_CHANGE_S,
    dt_s: float = DT_S,
    profiles: tuple[tuple[str, int, float], ...] = PROFILES,
) -> np.ndarray:
    """One candidate per profile (default the 8 FTS ones), (len(profiles), HORIZON, 2) ego frame, m.

    All profiles at once: one projection of the ego onto the reference, one quintic per distinct
    lane shift, one Frenet-to-ego conversion (this runs every cycle, also for the fallbacks).
    """
    t = dt_s * np.arange(1, HORIZON + 1)  # (T,)
    s0, l0, dl_ds = _frenet_start(ctx)
    shifts = np.array([p[1] for p in profiles], dtype=float)  # (P,)
    s = _arc_lengths(ctx, s0, speed_mps, np.array([p[2] for p in profiles], dtype=float), t, dt_s)
    unique, which = np.unique(shifts, return_inverse=True)
    dl0 = dl_ds * speed_mps  # lateral velocity
    lateral = np.stack([quintic_lateral(l0, dl0, u * lane_width_m, lane_change_s, t) for u in unique])
    return geo.frenet_to_xy(ctx.reference, s, lateral[which.reshape(-1)])


def propose_escapes(
    ctx: ScoringContext,
    speed_mps: float,
    lane_width_m: float = 4.0,
    dt_s: float = DT_S,
    profiles: tuple[tuple[str, int, float], ...] = ESCAPE_PROFILES,
) -> np.ndarray:
    """The escape members (len(profiles), HORIZON, 2), ego frame, m: each profile's speed profile,
    and a quintic lateral move to its lane laid out over :func:`escape_change_distance_m` of road."""
    t = dt_s * np.arange(1, HORIZON + 1)
    s0, l0, dl_ds = _frenet_start(ctx)
    s = _arc_lengths(ctx, s0, speed_mps, np.array([p[2] for p in profiles], dtype=float), t, dt_s)
    distance = escape_change_distance_m(speed_mps)
    lateral = np.stack([quintic_lateral(l0, dl_ds, p[1] * lane_width_m, distance, s[k] - s0)
                        for k, p in enumerate(profiles)])
    return geo.frenet_to_xy(ctx.reference, s, lateral)


def start_members(ctx: ScoringContext, speed_mps: float, lane_width_m: float = 4.0,
                  dt_s: float = DT_S) -> np.ndarray:
    """The start member (1, HORIZON, 2) ego frame, m, where the ego may drive off (``START_*``),
    else none (0, HORIZON, 2)."""
    if speed_mps >= START_BELOW_MPS:
        return np.zeros((0, HORIZON, 2))
    accel = mobil.own_lane_accel(ctx.agents_pos, ctx.agents_vel, ctx.reference, ctx.lane_width_m, speed_mps,
                                 ctx.speed_max_mps)
    if accel < START_MIN_ACCEL_MPS2:
        return np.zeros((0, HORIZON, 2))
    return propose(ctx, speed_mps, lane_width_m, dt_s=dt_s,
                   profiles=(("start", 0, min(accel, START_ACCEL_MAX_MPS2)),))
