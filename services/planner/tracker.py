"""Tracker: the selected 3 s trajectory → acceleration and steering for highway-env.

Longitudinal: the plan's own acceleration fed forward, plus a proportional correction of
the speed error (docs/design/scorer.md, "Tracker": chasing only the first segment's mean speed commands about half
the planned deceleration, and a 10 Hz replanner then never brakes as hard as it plans).
Lateral: pure pursuit on the plan, for highway-env's bicycle model whose reference point is
the vehicle centre (wheelbase = vehicle length).

Rate limits (when the caller passes the ego's measured acceleration and yaw rate, as the planning
cycle does): the command may change the acceleration by at most ``max_jerk_mps3``·dt and the yaw
rate by at most min(``max_yaw_accel_radps2``, ``max_lat_jerk_mps3`` / v)·dt per control step,
inside nuPlan's comfort bounds (4.13 m/s³ longitudinal jerk, 1.93 rad/s² yaw acceleration, 8.37 m/s³
total jerk). The lateral jerk v·ψ̈ is what a yaw-acceleration limit alone misses at highway speed:
1.8 rad/s² at 20 m/s is 36 m/s³. A plan is replanned 10 times a second, and a learned planner's
waypoints carry a few centimetres of noise; without the limits that noise becomes a jerk of
several m/s³ at every step. Braking harder than ``hard_brake_mps2`` is safety, not comfort: the
acceleration limit does not hold it back. The commanded acceleration is capped at
``max_accel_mps2`` (nuPlan's bound is 2.40 m/s²). At standstill the command never brakes: the
sim would roll the car backwards; only a back-off plan (``reverse``) rolls it back on purpose.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from services.common import geometry as geo
from services.common.contract.scene import Control

ACCEL_RANGE_MPS2 = (-8.0, 5.0)  # the sim's ContinuousAction range (emergency braking to -8)
STEERING_RANGE_RAD = (-np.pi / 4, np.pi / 4)


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    speed_gain_per_s: float = 1.0
    lookahead_time_s: float = 0.9
    lookahead_min_m: float = 6.0
    wheelbase_m: float = 5.0
    min_path_m: float = 1.0  # shorter plans (standing still) are tracked with zero steering
    dt_s: float = 0.5  # plan waypoint spacing
    control_dt_s: float = 0.1  # one control step (the sim's 10 Hz)
    max_jerk_mps3: float = 4.0
    max_yaw_accel_radps2: float = 1.8
    max_lat_jerk_mps3: float = 8.0  # lateral jerk ≈ v·(yaw acceleration): the yaw limit tightens with speed
    max_accel_mps2: float = 2.0  # commanded acceleration cap, inside nuPlan's 2.40 m/s² bound
    hard_brake_mps2: float = -4.0  # a command below this is never rate-limited


def yaw_rate_of_steering(steering_rad: float, speed_mps: float, wheelbase_m: float) -> float:
    """highway-env's bicycle model: yaw rate = v·sin β / (L/2) with β = atan(tan δ / 2)."""
    beta = np.arctan(0.5 * np.tan(steering_rad))
    return float(speed_mps * np.sin(beta) / (wheelbase_m / 2))


def steering_of_yaw_rate(yaw_rate_radps: float, speed_mps: float, wheelbase_m: float) -> float:
    """Inverse of :func:`yaw_rate_of_steering` (speed > 0; |sin β| clipped to 1)."""
    sin_beta = np.clip(yaw_rate_radps * (wheelbase_m / 2) / speed_mps, -1.0, 1.0)
    return float(np.arctan(2.0 * np.tan(np.arcsin(sin_beta))))


def track(
    plan: np.ndarray,
    speed_mps: float,
    step: int = 0,
    config: TrackerConfig | None = None,
    accel_now_mps2: float | None = None,
    yaw_rate_now_radps: float | None = None,
    reverse: bool = False,
) -> Control:
    """Control for ``plan`` (T, 2) ego frame, metres, waypoints ``config.dt_s`` apart.

    ``accel_now_mps2`` / ``yaw_rate_now_radps``: the ego's measured acceleration and yaw rate;
    each one given switches on its rate limit (see the module docstring). ``reverse``: the plan is
    a back-off (``backoff.back_off_plan``, straight backwards): the car may roll back at the plan's
    speed, with the wheels straight.
    """
    cfg = config or TrackerConfig()
    plan = np.asarray(plan, dtype=float)
    full = geo.with_origin(plan[None])[0]  # (T+1, 2)
    v_seg = geo.speeds(full, cfg.dt_s)  # (T,) mid-segment speeds at 0.25 s, 0.75 s, ...
    # signed along the ego's heading: a segment that points backwards asks for a stop, not for
    # driving forwards at its length (the car cannot reverse; the scorer flags such plans)
    v_seg = np.where(np.diff(full[:, 0]) < 0, -v_seg, v_seg)
    a_plan = (v_seg[1] - v_seg[0]) / cfg.dt_s if len(v_seg) > 1 else 0.0
    v_ref_now = v_seg[0] - a_plan * cfg.dt_s / 2  # planned speed at t = 0
    accel = a_plan + cfg.speed_gain_per_s * (v_ref_now - speed_mps)

    # pure pursuit: the point at the lookahead arc length along the plan
    seg_len = np.linalg.norm(np.diff(full, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    lookahead = max(cfg.lookahead_min_m, speed_mps * cfg.lookahead_time_s)
    if cum[-1] < cfg.min_path_m or reverse:
        steering = 0.0  # (nearly) standing still: a plan this short has no usable direction
    else:
        if lookahead > cum[-1]:  # extend the last segment
            direction = (full[-1] - full[-2]) / max(seg_len[-1], 1e-9)
            point = full[-1] + direction * (lookahead - cum[-1])
        else:
            point = geo.point_along_polyline(full, lookahead)
        alpha = np.arctan2(point[1], point[0])
        dist = max(float(np.linalg.norm(point)), 1e-3)
        steering = float(np.arctan(2.0 * cfg.wheelbase_m * np.sin(alpha) / dist))
    accel = float(np.clip(accel, ACCEL_RANGE_MPS2[0], min(ACCEL_RANGE_MPS2[1], cfg.max_accel_mps2)))
    steering = float(np.clip(steering, *STEERING_RANGE_RAD))
    if accel_now_mps2 is not None and accel >= cfg.hard_brake_mps2:
        step_a = cfg.max_jerk_mps3 * cfg.control_dt_s
        accel = float(np.clip(accel, accel_now_mps2 - step_a, accel_now_mps2 + step_a))
    if yaw_rate_now_radps is not None and speed_mps > 0.5:
        step_w = min(cfg.max_yaw_accel_radps2, cfg.max_lat_jerk_mps3 / speed_mps) * cfg.control_dt_s
        wanted = yaw_rate_of_steering(steering, speed_mps, cfg.wheelbase_m)
        limited = float(np.clip(wanted, yaw_rate_now_radps - step_w, yaw_rate_now_radps + step_w))
        if limited != wanted:
            steering = float(np.clip(steering_of_yaw_rate(limited, speed_mps, cfg.wheelbase_m),
                                     *STEERING_RANGE_RAD))
    # the car cannot reverse: never brake harder than stops it within this control step, and
    # pull a speed below zero back up (highway-env integrates v += a·dt without a floor; the jerk
    # limit kept braking on at standstill and the ego rolled backwards at up to 5 m/s)
    floor = -speed_mps / cfg.control_dt_s
    if accel < floor and not reverse:
        accel = float(min(floor, ACCEL_RANGE_MPS2[1], cfg.max_accel_mps2))
    return Control(step=step, accel_mps2=accel, steering_rad=steering)
