"""Evaluation metrics (docs/design/evaluation.md, "Metrics"): comfort rate, the paper's comfort metric,
temporal consistency, and the episode summaries.

Kinematic series of executed motion come from the ego's 10 Hz states; plan kinematics from
the plan's 0.5 s waypoints with the ego origin prepended. Every derivative uses its real
sample spacing.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from services.common import geometry as geo

#: nuPlan comfort bounds.
LON_ACCEL_RANGE_MPS2 = (-4.05, 2.40)
LAT_ACCEL_MAX_MPS2 = 4.89
YAW_RATE_MAX_RADPS = 0.95
YAW_ACCEL_MAX_RADPS2 = 1.93
LON_JERK_MAX_MPS3 = 4.13
JERK_MAX_MPS3 = 8.37

#: Weights w1..w6 of the paper's comfort metric (a_t, a_n, φ̇, j_t, j_n, κ̇); the paper gives
#: none, so all are 1.
COMFORT_METRIC_WEIGHTS = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
COMFORT_HORIZONS_S = (1.0, 2.0, 3.0)
WHEELBASE_M = 5.0  # highway-env's bicycle: reference at the centre, lf = lr = length / 2


@dataclasses.dataclass
class Kinematics:
    """Kinematic series sampled every ``dt_s`` (all (..., T))."""

    dt_s: float
    speed: np.ndarray
    a_t: np.ndarray  # longitudinal acceleration
    a_n: np.ndarray  # lateral acceleration
    yaw_rate: np.ndarray
    yaw_accel: np.ndarray
    j_t: np.ndarray  # longitudinal jerk
    j_n: np.ndarray  # lateral jerk
    jerk: np.ndarray  # |jerk vector|
    curvature: np.ndarray
    curvature_rate: np.ndarray
    steering_rate: np.ndarray


def kinematics_from_states(
    speed: np.ndarray, heading: np.ndarray, dt_s: float
) -> Kinematics:
    """Kinematics of executed motion from speed (T,) and heading (T,) series."""
    speed = np.asarray(speed, dtype=float)
    heading = np.unwrap(np.asarray(heading, dtype=float))
    d = lambda x: np.gradient(x, dt_s) if len(x) > 1 else np.zeros_like(x)  # noqa: E731
    yaw_rate = d(heading)
    a_t = d(speed)
    a_n = speed * yaw_rate
    j_t = d(a_t)
    j_n = d(a_n)
    kappa = np.where(np.abs(speed) > 0.1, yaw_rate / np.maximum(np.abs(speed), 0.1), 0.0)
    steering = np.arctan(WHEELBASE_M * kappa)
    return Kinematics(
        dt_s=dt_s,
        speed=speed,
        a_t=a_t,
        a_n=a_n,
        yaw_rate=yaw_rate,
        yaw_accel=d(yaw_rate),
        j_t=j_t,
        j_n=j_n,
        jerk=np.hypot(j_t, j_n),
        curvature=kappa,
        curvature_rate=d(kappa),
        steering_rate=d(steering),
    )


def kinematics_from_waypoints(points: np.ndarray, dt_s: float = 0.5) -> Kinematics:
    """Kinematics of a plan (T, 2), ego frame, with the origin prepended."""
    full = geo.with_origin(np.asarray(points, dtype=float)[None])[0]
    vel = geo.gradient(full, dt_s)
    speed = np.linalg.norm(vel, axis=-1)
    heading = np.arctan2(vel[:, 1], vel[:, 0])
    return kinematics_from_states(speed, heading, dt_s)


def within_comfort_bounds(k: Kinematics) -> np.ndarray:
    """Per-sample bool: all nuPlan comfort bounds hold."""
    lo, hi = LON_ACCEL_RANGE_MPS2
    return (
        (k.a_t >= lo)
        & (k.a_t <= hi)
        & (np.abs(k.a_n) <= LAT_ACCEL_MAX_MPS2)
        & (np.abs(k.yaw_rate) <= YAW_RATE_MAX_RADPS)
        & (np.abs(k.yaw_accel) <= YAW_ACCEL_MAX_RADPS2)
        & (np.abs(k.j_t) <= LON_JERK_MAX_MPS3)
        & (np.abs(k.jerk) <= JERK_MAX_MPS3)
    )


#: What :func:`comfort_outside` counts as the start of an episode (s): highway-env spawns the ego at
#: 25 m/s among the traffic, often close behind a braking car.
SPAWN_S = 2.0


def comfort_outside(k: Kinematics, spawn_s: float = SPAWN_S) -> dict[str, int]:
    """Where an executed series leaves the comfort bounds: ``samples`` in all, ``outside`` them,
    and of those the ones in the first ``spawn_s`` (``after_spawn`` are the rest) and the ones
    braking harder than the bound (``braking``). Counts, so that episodes add up."""
    outside = ~within_comfort_bounds(k)
    early = np.arange(outside.shape[-1]) * k.dt_s < spawn_s
    return {"samples": int(outside.size), "outside": int(outside.sum()),
            "in_spawn": int((outside & early).sum()), "after_spawn": int((outside & ~early).sum()),
            "braking": int((outside & (k.a_t < LON_ACCEL_RANGE_MPS2[0])).sum())}


def plan_is_comfortable(points: np.ndarray, dt_s: float = 0.5) -> bool:
    return bool(within_comfort_bounds(kinematics_from_waypoints(points, dt_s)).all())


def comfort_metric(k: Kinematics, k_ref: Kinematics, start: int = 0) -> float:
    """The paper's metric: Σ_{T∈{1,2,3} s} ∫₀^T Σ w_i |x_i − x_i*| dt from sample ``start``.

    x = (a_t, a_n, φ̇, j_t, j_n, κ̇); ``k_ref`` is the expert (ground truth). Lower is better.
    """
    terms = (
        (k.a_t, k_ref.a_t),
        (k.a_n, k_ref.a_n),
        (k.steering_rate, k_ref.steering_rate),
        (k.j_t, k_ref.j_t),
        (k.j_n, k_ref.j_n),
        (k.curvature_rate, k_ref.curvature_rate),
    )
    total = 0.0
    for horizon in COMFORT_HORIZONS_S:
        n = int(round(horizon / k.dt_s))
        stop = start + n
        for w, (x, x_ref) in zip(COMFORT_METRIC_WEIGHTS, terms):
            total += w * float(np.abs(x[start:stop] - x_ref[start:stop]).sum() * k.dt_s)
    return total


def executed_comfort_metric(k: Kinematics, k_ref: Kinematics, window_s: float = 1.0) -> float:
    """Mean of :func:`comfort_metric` over windows starting every ``window_s`` in the
    overlap of the two runs (the executed motion against the expert's on the same seed)."""
    n = min(len(k.a_t), len(k_ref.a_t))
    horizon = int(round(max(COMFORT_HORIZONS_S) / k.dt_s))
    stride = max(int(round(window_s / k.dt_s)), 1)
    starts = range(0, n - horizon + 1, stride)
    values = [comfort_metric(k, k_ref, s) for s in starts]
    return float(np.mean(values)) if values else float("nan")


def plan_shift_distance(
    prev_plan: np.ndarray,
    plan: np.ndarray,
    prev_pose: tuple[float, float, float],
    pose: tuple[float, float, float],
    interval_s: float,
    dt_s: float = 0.5,
) -> float:
    """Temporal consistency of two consecutive plans: mean distance over their overlap.

    ``prev_plan`` (made at ``prev_pose``, ego frame) is shifted by ``interval_s`` — sampled at
    t + interval — and moved into the current ego frame; compared with ``plan`` at t for
    every waypoint time t where t + interval stays within the previous horizon.
    """
    prev_full = geo.with_origin(np.asarray(prev_plan, dtype=float)[None])[0]
    times_prev = dt_s * np.arange(prev_full.shape[0])
    times = dt_s * np.arange(1, plan.shape[0] + 1)
    keep = times + interval_s <= times_prev[-1] + 1e-9
    if not keep.any():
        return float("nan")
    shifted = np.stack(
        [
            np.interp(times[keep] + interval_s, times_prev, prev_full[:, 0]),
            np.interp(times[keep] + interval_s, times_prev, prev_full[:, 1]),
        ],
        axis=-1,
    )
    world = geo.ego_to_world(shifted, np.array(prev_pose[:2]), prev_pose[2])
    now = geo.world_to_ego(world, np.array(pose[:2]), pose[2])
    return float(np.linalg.norm(now - plan[keep], axis=-1).mean())


def percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": float("nan"), "p99": float("nan")}
    arr = np.asarray(values, dtype=float)
    return {"p50": float(np.percentile(arr, 50)), "p99": float(np.percentile(arr, 99))}
