"""Tracker: the selected 3 s trajectory → acceleration and steering for highway-env.

Longitudinal: the plan's own acceleration fed forward, plus a proportional correction of
the speed error (DESIGN.md: chasing only the first segment's mean speed commands about half
the planned deceleration, and a 10 Hz replanner then never brakes as hard as it plans).
Lateral: pure pursuit on the plan, for highway-env's bicycle model whose reference point is
the vehicle centre (wheelbase = vehicle length).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from services.common import geometry as geo
from services.common.messages import Control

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


def track(
    plan: np.ndarray, speed_mps: float, step: int = 0, config: TrackerConfig | None = None
) -> Control:
    """Control for ``plan`` (T, 2) ego frame, metres, waypoints ``config.dt_s`` apart."""
    cfg = config or TrackerConfig()
    plan = np.asarray(plan, dtype=float)
    full = geo.with_origin(plan[None])[0]  # (T+1, 2)
    v_seg = geo.speeds(full, cfg.dt_s)  # (T,) mid-segment speeds at 0.25 s, 0.75 s, ...
    a_plan = (v_seg[1] - v_seg[0]) / cfg.dt_s if len(v_seg) > 1 else 0.0
    v_ref_now = v_seg[0] - a_plan * cfg.dt_s / 2  # planned speed at t = 0
    accel = a_plan + cfg.speed_gain_per_s * (v_ref_now - speed_mps)

    # pure pursuit: the point at the lookahead arc length along the plan
    seg_len = np.linalg.norm(np.diff(full, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    lookahead = max(cfg.lookahead_min_m, speed_mps * cfg.lookahead_time_s)
    if cum[-1] < cfg.min_path_m:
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
    return Control(
        step=step,
        accel_mps2=float(np.clip(accel, *ACCEL_RANGE_MPS2)),
        steering_rad=float(np.clip(steering, *STEERING_RANGE_RAD)),
    )
