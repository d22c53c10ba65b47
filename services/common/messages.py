"""Message types shared by every service: the wire contract of ComDrive.

All types are ``msgspec.Struct`` s. They are encoded as msgpack on the bus (see
``services.common.bus``) and validated on decode: every float must be finite, and the
``__post_init__`` checks below reject shapes that would otherwise surface as a traceback
deep inside a consumer. A struct that decoded is trusted from then on.

Frames and units
----------------
* World frame: highway-env's road frame, metres. highway-env's ``y`` grows towards the
  higher lane indices (downwards on its rendering); headings are ``atan2(vy, vx)`` in that
  same frame, so all rotations below are ordinary right-handed maths in (x, y).
* Ego frame: origin at the ego's centre, ``x`` along its heading, ``y`` rotated +90°
  from it (towards higher lane indices on a straight highway).
* Time: ``sim_time_s`` is simulation time; trajectories are sampled every ``dt_s``.
"""

from __future__ import annotations

import itertools
import math

import msgspec

#: Version tag of this message contract; carried by the bus in every encoding tag.
SCHEMA_VERSION = 1


def _check_finite(name: str, *values: float) -> None:
    if math.isfinite(sum(values)):  # a NaN or an infinity makes the sum non-finite (see below)
        return
    for value in values:
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value!r}")


def _check_points(name: str, points: list[tuple[float, float]]) -> None:
    # A NaN or an infinity makes the sum non-finite, so a finite sum proves every coordinate
    # finite in one C-level pass (a scene's lanes hold ~160 points; checking them one by one was
    # half of a SceneState's decode). Otherwise the point-wise check finds the culprit (or lets
    # through finite values whose sum overflowed).
    if math.isfinite(sum(itertools.chain.from_iterable(points))):
        return
    for point in points:
        _check_finite(name, *point)


class AgentState(msgspec.Struct, frozen=True):
    """One other road user, world frame."""

    id: int
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    vx_mps: float
    vy_mps: float
    length_m: float = 5.0
    width_m: float = 2.0

    def __post_init__(self) -> None:
        _check_finite(
            "AgentState",
            self.x_m, self.y_m, self.heading_rad, self.speed_mps,
            self.vx_mps, self.vy_mps, self.length_m, self.width_m,
        )
        if self.length_m <= 0 or self.width_m <= 0:
            raise ValueError("AgentState size must be positive")


class EgoState(msgspec.Struct, frozen=True):
    """The controlled vehicle, world frame, with its kinematics (the planner's K condition)."""

    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    accel_mps2: float = 0.0
    yaw_rate_radps: float = 0.0
    steering_rad: float = 0.0
    length_m: float = 5.0
    width_m: float = 2.0

    def __post_init__(self) -> None:
        _check_finite(
            "EgoState",
            self.x_m, self.y_m, self.heading_rad, self.speed_mps, self.accel_mps2,
            self.yaw_rate_radps, self.steering_rad, self.length_m, self.width_m,
        )
        if self.length_m <= 0 or self.width_m <= 0:
            raise ValueError("EgoState size must be positive")


class LaneGeometry(msgspec.Struct, frozen=True):
    """A lane near the ego as a sampled centreline polyline (world frame, metres)."""

    id: str  # highway-env lane index "from>to#i"
    centerline: list[tuple[float, float]]
    width_m: float
    speed_limit_mps: float

    def __post_init__(self) -> None:
        if len(self.centerline) < 2:
            raise ValueError(f"lane {self.id!r}: centreline needs >= 2 points")
        _check_points(f"lane {self.id!r} centreline", self.centerline)
        _check_finite("LaneGeometry", self.width_m, self.speed_limit_mps)
        if self.width_m <= 0:
            raise ValueError(f"lane {self.id!r}: width must be positive")


class SceneState(msgspec.Struct, frozen=True):
    """Everything the planner needs for one 10 Hz cycle (produced by the sim).

    ``ego_lane`` indexes ``lanes`` (the lane the ego is on, the Frenet reference);
    ``route_lanes`` indexes ``lanes`` along the navigation route, in order;
    ``target_*`` is the navigation target point; ``speed_min_mps``/``speed_max_mps`` the
    road's speed band used by the style-dependent speed cost.
    """

    scenario: str
    seed: int
    step: int
    sim_time_s: float
    dt_s: float
    ego: EgoState
    agents: list[AgentState]
    lanes: list[LaneGeometry]
    ego_lane: int
    target_x_m: float
    target_y_m: float
    speed_min_mps: float
    speed_max_mps: float
    lane_index: int = 0  # index of the ego's lane among its side lanes (0 = first)
    lane_count: int = 1
    crashed: bool = False
    on_road: bool = True
    vehicle: str = "ego"

    def __post_init__(self) -> None:
        _check_finite(
            "SceneState", self.sim_time_s, self.dt_s, self.target_x_m, self.target_y_m,
            self.speed_min_mps, self.speed_max_mps,
        )
        if self.dt_s <= 0:
            raise ValueError(f"SceneState.dt_s must be positive, got {self.dt_s}")
        if self.lanes and not 0 <= self.ego_lane < len(self.lanes):
            raise ValueError(f"SceneState.ego_lane {self.ego_lane} out of range")
        if not 0 < self.speed_min_mps <= self.speed_max_mps:
            raise ValueError("SceneState speed band must satisfy 0 < min <= max")
        if self.lane_count < 1 or not 0 <= self.lane_index < self.lane_count:
            raise ValueError(
                f"SceneState lane_index {self.lane_index} / lane_count {self.lane_count} "
                "must satisfy 0 <= index < count"
            )


class Trajectory(msgspec.Struct, frozen=True):
    """A planned path: ``points`` at ``dt_s``, ``dt_s``·2, … in the ego frame of ``step``."""

    points: list[tuple[float, float]]  # (T, 2) ego frame, metres
    dt_s: float = 0.5
    step: int = 0

    def __post_init__(self) -> None:
        if not self.points:
            raise ValueError("Trajectory needs at least one point")
        _check_points("Trajectory", self.points)
        _check_finite("Trajectory.dt_s", self.dt_s)
        if self.dt_s <= 0:
            raise ValueError("Trajectory.dt_s must be positive")


class Control(msgspec.Struct, frozen=True):
    """Actuation for one sim step: answers the scene of ``step``.

    ``plan_age_s``: in real-time mode, the age (sim s) of the plan the tracker followed, made for
    an earlier scene and shifted to this one (0 in lockstep: the plan of this very scene).
    ``stale_plan``: the planner had no plan of this episode yet, or only one older than its bound
    (a fault), and brakes along the lane instead (``planner.realtime``).
    """

    step: int
    accel_mps2: float
    steering_rad: float
    fallback: bool = False  # True when produced by a safety fallback, not the planner
    plan_age_s: float = 0.0
    stale_plan: bool = False

    def __post_init__(self) -> None:
        _check_finite("Control", self.accel_mps2, self.steering_rad, self.plan_age_s)
