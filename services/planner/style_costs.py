"""Style authority: what a style in force changes in the scorer (docs/design/style.md).

The VLM moves the scorer's weights and names a style; the car drives differently only if the
candidate set holds behaviourally different options and each weighted term varies across them in
the direction its weight's name promises. Without a style (no decision yet, or the TTL expired)
the scorer is the paper's base DATS on the proposer's own set, unchanged. With a style in force:

* **Pace variants** (:func:`pace_variants`): every own candidate's path is also offered driven
  ``PACE_OFFSETS_MPS2`` slower and faster (the same geometry, its arc length moved by
  ``Δa·t²/2``). The diffusion model's planned speed barely follows its ``set_speed`` condition
  (``comdrive bench set-speed``; docs/design/style.md), so its start noise alone spans no speed
  choice; the variants keep the learned path and give the weights something to choose between.
* **C_speed** is two-sided against the style's target speed (:func:`target_speed`): aggressive,
  the road's top speed, for each plan at most the speed from which it still settles behind its
  path's leader braking at ``APPROACH_DECEL_MPS2`` (:func:`approach_speed`: fast on a free road,
  easing off early towards a slow queue instead of braking hard at it; what a path behind a slow
  car loses against a free one still counts, so a free lane beside keeps its pull); conservative, ``CONSERVATIVE_SPEED_SHARE`` of the band's lower edge and
  at most the leader's speed. ``|v_end − v*| / v*``, at the speed the plan ends at.
* **C_dis** is measured to the style's target point: on the way to the navigation target, as far
  as the target speed goes in the horizon, so progress beyond the conservative pace costs instead
  of paying (:func:`c_dis_style`).
* **C_coll** keeps the hard rule (0/1, lexicographic, the margin unchanged) and adds a graded
  risk below it for collision-free candidates (:func:`c_risk`): intrusion into the style's time gap
  (``RISK_TIME_GAP_S``) to the car ahead in the plan's path where the plan ends, and time to
  collision under ``RISK_TTC_S``, scaled by ``RISK_SHARE``. Raising w_coll buys headway; no weight
  moves the hard rule.
* **C_lon** counts longitudinal acceleration and jerk from the measured state
  (:func:`c_lon_style`): the mean squared acceleration over ``A_LON_REF_MPS2`` and jerk over j_max,
  the first jerk the step from the ego's measured acceleration.
* **Lane-change eagerness**: MOBIL's gain threshold and imposed-braking limit for the escapes
  follow the style (:data:`MOBIL_BY_STYLE`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from services.common import geometry as geo

DT_S = 0.5
EPS = 1e-6
J_MAX_MPS3 = 5.0

#: Pace variants of each own candidate (m/s², added to its longitudinal profile).
PACE_OFFSETS_MPS2: tuple[float, ...] = (-0.75, 0.75)
#: Conservative target speed: this share of the road band's lower edge, at most the leader's speed.
CONSERVATIVE_SPEED_SHARE = 0.8
#: A leader further ahead than this does not cap the conservative target (m, centre to centre).
LEADER_RANGE_M = 80.0
#: The floor of any target speed (m/s): a style never asks the car to stand.
MIN_TARGET_SPEED_MPS = 3.0
#: Graded risk: the time gap a plan should keep to the car ahead, by style (the expert drivers of
#: the training data want 1 to 2 s), the time to collision under which closing in counts, and the
#: most a collision-free plan's risk can cost (C_coll < 1).
RISK_TIME_GAP_S: dict[str, float] = {"aggressive": 1.5, "conservative": 4.0}
RISK_TTC_S = 6.0
RISK_SHARE = 1.0
#: An agent is in the plan's path at a waypoint within this lateral distance of it (m).
PATH_HALF_WIDTH_M = 2.0
#: The aggressive target speed of a plan is at most what lets it settle behind its path's leader
#: braking this hard (m/s², :func:`approach_speed`): fast where the road is free, never a late stop.
APPROACH_DECEL_MPS2 = 1.0
#: C_lon: acceleration normaliser (m/s²; about nuPlan's longitudinal deceleration bound, 4.05).
A_LON_REF_MPS2 = 4.0


class MobilParams(NamedTuple):
    """MOBIL gain threshold (m/s²) and the braking a lane change may impose (m/s²). ``by_cost``:
    where MOBIL wants no escape, one it finds safe (whatever its gain) still competes with the
    scorer's choice on C_total."""

    min_gain_mps2: float
    max_braking_imposed_mps2: float
    by_cost: bool = False


#: Lane-change eagerness per style; None: the base gate (``mobil`` defaults). Aggressive: a lower
#: gain threshold, and a lane change MOBIL finds safe is also taken wherever it pays in the
#: scorer's terms (progress, target speed): highway-env's IDM traffic moves at about the same speed
#: in every lane, so MOBIL's acceleration gain seldom clears even 0.1 m/s² there, while a free lane
#: beside still lets the car make progress.
MOBIL_BY_STYLE: dict[str | None, MobilParams] = {
    None: MobilParams(1.0, 2.0),
    "aggressive": MobilParams(0.4, 2.0, by_cost=True),
    "conservative": MobilParams(2.0, 1.0),
}


def leader_speed(agents_pos: np.ndarray, agents_vel: np.ndarray, half_width_m: float = PATH_HALF_WIDTH_M,
                 range_m: float = LEADER_RANGE_M) -> float | None:
    """Speed along +x of the nearest agent ahead of the ego (ego frame) within ``half_width_m``
    sideways and ``range_m`` ahead; None without one."""
    if not len(agents_pos):
        return None
    ahead = (agents_pos[:, 0] > 0) & (agents_pos[:, 0] < range_m) & (np.abs(agents_pos[:, 1]) < half_width_m)
    if not ahead.any():
        return None
    i = int(np.argmin(np.where(ahead, agents_pos[:, 0], np.inf)))
    return float(agents_vel[i, 0])


def target_speed(style: str, speed_min_mps: float, speed_max_mps: float, leader_mps: float | None) -> float:
    """The style's target speed (m/s): aggressive, the road's top speed; conservative,
    ``CONSERVATIVE_SPEED_SHARE`` × the band's lower edge, at most the leader's speed."""
    if style == "aggressive":
        return max(float(speed_max_mps), MIN_TARGET_SPEED_MPS)
    if style == "conservative":
        v = CONSERVATIVE_SPEED_SHARE * float(speed_min_mps)
        if leader_mps is not None:
            v = min(v, leader_mps)
        return max(v, MIN_TARGET_SPEED_MPS)
    raise ValueError(f"unknown style {style!r} (valid: aggressive, conservative)")


def c_speed_style(points: np.ndarray, v_target: float, dt_s: float = DT_S,
                  v_path: np.ndarray | None = None) -> np.ndarray:
    """|v_end − v*| / v* (N,): v_end the speed over the plan's last segment, the speed it leads to.
    (Within a 3 s horizon the mean speed of a plan that closes a large gap to the target moves by
    half as much: too little to weigh against the acceleration it takes.)

    ``v_path`` (N,): what each plan's path allows of the style's target, at most v*
    (:func:`approach_speed`, clipped by the caller): then |v_end − v_path| / v_path + (v* − v_path)
    / v*, so a plan matches its path's speed, and a path that allows less than v* (behind a slow
    car) costs what it loses against a free one."""
    v_end = geo.speeds(geo.with_origin(points), dt_s)[:, -1]
    if v_path is None:
        return np.abs(v_end - v_target) / v_target
    return np.abs(v_end - v_path) / v_path + (v_target - v_path) / v_target


def c_dis_style(points: np.ndarray, target: np.ndarray, v_target: float, v_max: float,
                horizon_s: float) -> np.ndarray:
    """Distance (N,) from the plan's end to the style's target point: towards the navigation
    ``target`` (ego frame), ``v_target × horizon_s`` away (no further than the target), over one
    second of travel at ``v_max`` (floored at 10 m), as the base C_dis is normalised."""
    dist = float(np.linalg.norm(target))
    direction = target / dist if dist > EPS else np.array([1.0, 0.0])
    goal = direction * min(dist, v_target * horizon_s) if dist > EPS else direction * v_target * horizon_s
    return np.linalg.norm(points[:, -1, :] - goal[None, :], axis=-1) / max(v_max, 10.0)


def c_lon_style(points: np.ndarray, speed_mps: float, accel_mps2: float, dt_s: float = DT_S,
                j_max: float = J_MAX_MPS3) -> np.ndarray:
    """mean (a/A_LON_REF)² + mean (j/j_max)² (N,) over the horizon, from the ego's measured speed and
    acceleration on: the first acceleration is from the speed now to the first segment's (half a
    segment later), the first jerk the step from the measured acceleration. Quadratic, so that a
    gentle 0.75 m/s² change from rest costs 0.05 and a 1.5 m/s² one four times that."""
    v = geo.speeds(geo.with_origin(points), dt_s)  # (N, T) at the segments' mid-times
    n = v.shape[0]
    dv = np.diff(np.concatenate([np.full((n, 1), speed_mps), v], axis=1), axis=1)
    spans = np.concatenate([[0.5 * dt_s], np.full(v.shape[1] - 1, dt_s)])
    accel = dv / spans  # (N, T)
    jerk = np.diff(np.concatenate([np.full((n, 1), accel_mps2), accel], axis=1), axis=1) / dt_s
    return ((accel / A_LON_REF_MPS2) ** 2).mean(axis=1) + ((jerk / j_max) ** 2).mean(axis=1)


class PathLeader(NamedTuple):
    """The nearest agent ahead in each plan's path at each waypoint: its bumper gap (m; inf
    without one) and its speed along the ego's heading there (m/s), both (N, T)."""

    gap_m: np.ndarray
    speed_mps: np.ndarray


def path_leader(points: np.ndarray, unit: np.ndarray, agents_future: np.ndarray, agents_length: np.ndarray,
                ego_length_m: float, dt_s: float = DT_S) -> PathLeader:
    """The :class:`PathLeader` of plans ``points`` (N, T, 2) among ``agents_future`` (A, T, 2) at the
    waypoint times: within ``PATH_HALF_WIDTH_M`` of the plan sideways, ahead along ``unit`` (N, T, 2),
    the ego's heading at each waypoint."""
    n, t = points.shape[:2]
    if not agents_future.shape[0]:
        return PathLeader(np.full((n, t), np.inf), np.zeros((n, t)))
    rel = agents_future[None] - points[:, None]  # (N, A, T, 2)
    along = np.einsum("natk,ntk->nat", rel, unit)
    side = np.abs(rel[..., 0] * unit[:, None, :, 1] - rel[..., 1] * unit[:, None, :, 0])
    gap = along - 0.5 * (ego_length_m + agents_length[None, :, None])
    ahead = (along > 0) & (side < PATH_HALF_WIDTH_M)
    agent_vel = np.gradient(agents_future, dt_s, axis=1) if t > 1 else np.zeros_like(agents_future)
    agent_along = np.einsum("atk,ntk->nat", agent_vel, unit)
    gap = np.where(ahead, np.maximum(gap, 0.0), np.inf)
    nearest = np.argmin(gap, axis=1)  # (N, T)
    g = np.take_along_axis(gap, nearest[:, None], axis=1)[:, 0]  # (N, T)
    v_lead = np.take_along_axis(agent_along, nearest[:, None], axis=1)[:, 0]
    return PathLeader(g, np.where(np.isfinite(g), v_lead, 0.0))


def c_risk(points: np.ndarray, unit: np.ndarray, speed: np.ndarray, agents_future: np.ndarray,
           agents_length: np.ndarray, ego_length_m: float, time_gap_s: float, dt_s: float = DT_S,
           leader: PathLeader | None = None) -> np.ndarray:
    """Graded risk (N,) in [0, 1] towards the nearest agent ahead in the plan's path
    (``agents_future`` (A, T, 2) at the waypoint times; ``leader``: its :func:`path_leader`, when the
    caller has it already): the larger of

    * the time-gap intrusion ``((τ − THW)/τ)²`` where the plan ends (THW: bumper gap over the plan's
      speed there; the headway the plan leads to, which a 3 s plan can change, unlike the headway
      along the way), τ = ``time_gap_s`` (the style's, ``RISK_TIME_GAP_S``);
    * the closing-in ``((TTC* − TTC)/TTC*)²`` at its worst waypoint (TTC: gap over closing speed),
      TTC* = ``RISK_TTC_S``.

    Squared, so the headway a weight buys grows with the weight (the marginal gain shrinks towards τ).
    ``unit`` (N, T, 2) and ``speed`` (N, T): the ego's heading and speed at each waypoint (the
    ``collision._ego_poses``)."""
    n = points.shape[0]
    if not agents_future.shape[0]:
        return np.zeros(n)
    g, v_lead = leader or path_leader(points, unit, agents_future, agents_length, ego_length_m, dt_s)
    thw_end = np.where(np.isfinite(g[:, -1]), g[:, -1] / np.maximum(speed[:, -1], 1.0), np.inf)
    intrusion = np.clip((time_gap_s - thw_end) / time_gap_s, 0.0, 1.0) ** 2
    closing = speed - v_lead
    ttc = np.where(np.isfinite(g) & (closing > 0.1), g / np.maximum(closing, 0.1), np.inf)
    closing_in = np.clip((RISK_TTC_S - ttc) / RISK_TTC_S, 0.0, 1.0).max(axis=1) ** 2
    return np.maximum(intrusion, closing_in)


def approach_speed(leader: PathLeader, time_gap_s: float, decel_mps2: float = APPROACH_DECEL_MPS2) -> np.ndarray:
    """The fastest speed (N,) at each plan's end from which it still settles ``time_gap_s`` behind
    its path's leader there braking at ``decel_mps2``: v_lead + √(2·b·(gap − τ·v_lead)); inf without
    a leader."""
    g, v_lead = leader.gap_m[:, -1], np.maximum(leader.speed_mps[:, -1], 0.0)
    room = np.maximum(np.where(np.isfinite(g), g, 0.0) - time_gap_s * v_lead, 0.0)
    return np.where(np.isfinite(g), v_lead + np.sqrt(2.0 * decel_mps2 * room), np.inf)


def pace_variants(points: np.ndarray, speed_cap_mps: float, offsets_mps2: tuple[float, ...] = PACE_OFFSETS_MPS2,
                  dt_s: float = DT_S) -> np.ndarray:
    """Each candidate's path driven at each pace offset: (len(offsets)·N, T, 2), offset-major.

    Waypoint k of a variant lies at arc length ``s_k + Δa·t_k²/2`` along the candidate's own path
    (never backwards: the arc length does not decrease; no segment faster than ``speed_cap_mps``),
    past the path's end along its last segment's direction (+x for a path standing still)."""
    points = np.asarray(points, dtype=float)
    n, t = points.shape[:2]
    full = geo.with_origin(points)  # (N, T+1, 2)
    seg = np.diff(full, axis=1)
    seg_len = np.linalg.norm(seg, axis=-1)
    arc = np.concatenate([np.zeros((n, 1)), np.cumsum(seg_len, axis=1)], axis=1)  # (N, T+1)
    times = dt_s * np.arange(t + 1)
    out = np.empty((len(offsets_mps2), n, t, 2))
    for i, da in enumerate(offsets_mps2):
        s_new = np.maximum.accumulate(np.maximum(arc + 0.5 * da * times**2, 0.0), axis=1)
        step = np.minimum(np.diff(s_new, axis=1), speed_cap_mps * dt_s)
        s_new = np.concatenate([np.zeros((n, 1)), np.cumsum(step, axis=1)], axis=1)[:, 1:]  # (N, T)
        for c in range(n):
            out[i, c] = _point_at_arc(full[c], arc[c], seg[c], seg_len[c], s_new[c])
    return out.reshape(len(offsets_mps2) * n, t, 2)


def _point_at_arc(full: np.ndarray, arc: np.ndarray, seg: np.ndarray, seg_len: np.ndarray,
                  s: np.ndarray) -> np.ndarray:
    """Points (K, 2) at arc lengths ``s`` (K,) along the polyline ``full`` (T+1, 2), extended past
    its end along its last moving segment."""
    moving = np.flatnonzero(seg_len > 1e-3)
    direction = seg[moving[-1]] / seg_len[moving[-1]] if len(moving) else np.array([1.0, 0.0])
    end = arc[-1]
    inside = np.minimum(s, end)
    if end > 1e-9:
        # np.interp needs increasing xp: a standing-still segment repeats an arc length
        xp, keep = np.unique(arc, return_index=True)
        pts = np.stack([np.interp(inside, xp, full[keep, 0]), np.interp(inside, xp, full[keep, 1])], axis=1)
    else:
        pts = np.repeat(full[:1], len(s), axis=0)
    return pts + np.maximum(s - end, 0.0)[:, None] * direction[None, :]
