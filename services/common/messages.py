"""Message types shared by every service: the wire contract of ComDrive.

All types are ``msgspec.Struct`` s. They are encoded as msgpack on the bus (see
``services.common.bus``) and validated on decode: every float must be finite (the
:data:`Finite` constraint, or a ``__post_init__`` check), and the ``__post_init__`` checks
below reject shapes that would otherwise surface as a traceback deep inside a consumer. A
struct that decoded is trusted from then on. The scene, decoded at 10 Hz by every service,
keeps its per-agent and per-lane work in C: its agents, ego and lanes are ``array_like``
(fields by position) with constrained floats, and lane points are packed bytes.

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
import secrets
import sys
from typing import Annotated

import msgspec
import numpy as np

#: Version tag of this message contract; carried by the bus in every encoding tag.
#: v2: lane centrelines packed as float64 bytes (``LaneGeometry.centerline_xy``); agents, the
#: ego and lanes encoded as arrays of their fields in declaration order (``array_like``), not maps.
#: v3: every agent carries its yaw rate (``AgentState.yaw_rate_radps``). A v2 peer would drop the
#: field without a word (array_like ignores trailing fields); the tag makes it refuse the sample.
#: v4: every scene carries the id of its episode (``SceneState.episode_id``); a consumer asks it,
#: through :class:`EpisodeTracker`, whether a new episode began, instead of guessing from the step
#: or the sim time starting over.
SCHEMA_VERSION = 4

#: Bytes of one packed (x, y) float64 point.
_POINT_BYTES = 16


def _packed_floats(data: bytes):
    """The little-endian float64s packed in ``data``, as a sequence (no copy on little-endian)."""
    if sys.byteorder == "little":
        return memoryview(data).cast("d")
    return np.frombuffer(data, dtype="<f8").tolist()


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


#: A finite float, checked by msgspec's decoder in C (NaN and ±inf fail the bounds); the structs
#: decoded by the dozen in every scene use these instead of a ``__post_init__`` (a Python call
#: per agent was a third of a scene's decode on the bus hop).
Finite = Annotated[float, msgspec.Meta(ge=-sys.float_info.max, le=sys.float_info.max)]
#: A finite float > 0 (a vehicle's size).
Positive = Annotated[float, msgspec.Meta(gt=0.0, le=sys.float_info.max)]
#: An index or count >= 0.
NonNegative = Annotated[int, msgspec.Meta(ge=0)]
#: A lane centreline: at least two packed (x, y) float64 points. That they are whole points and
#: finite is checked by the scene that carries the lanes (:func:`_check_centrelines`), in one pass.
PackedPoints = Annotated[bytes, msgspec.Meta(min_length=2 * _POINT_BYTES)]
#: An episode's id: 1 to 64 ASCII letters, digits, ``.``, ``_`` or ``-`` (the sim draws 16 hex
#: digits, :func:`new_episode_id`).
EpisodeId = Annotated[str, msgspec.Meta(pattern=r"^[0-9A-Za-z._-]{1,64}\Z")]


def new_episode_id() -> str:
    """A fresh episode id: 16 random hex digits, so that no two episodes share one, not even
    those of a restarted sim (whose steps and sim time start over like a new episode's)."""
    return secrets.token_hex(8)


def _check_centrelines(lanes: list[LaneGeometry]) -> None:
    """Raise ValueError unless every lane's centreline is whole (x, y) float64 points, all finite.

    One loop over the scene's lanes and one sum per lane, where a ``__post_init__`` per lane was
    half of a scene's decode on the bus hop (docs/design/bus.md, "Scene payload").
    """
    total = 0.0
    for lane in lanes:
        size = len(lane.centerline_xy)
        if size % _POINT_BYTES:
            raise ValueError(f"lane {lane.id!r}: centreline of {size} bytes is not a whole number of "
                             f"{_POINT_BYTES}-byte (x, y) float64 points")
        total += sum(_packed_floats(lane.centerline_xy))
    if math.isfinite(total):  # a NaN or an infinity makes the sum non-finite
        return
    for lane in lanes:  # the culprit, or finite points whose sum overflowed
        _check_finite(f"lane {lane.id!r} centreline", *_packed_floats(lane.centerline_xy))


class AgentState(msgspec.Struct, frozen=True, array_like=True):
    """One other road user, world frame. Decoding checks every float finite and the size > 0."""

    id: int
    x_m: Finite
    y_m: Finite
    heading_rad: Finite
    speed_mps: Finite
    vx_mps: Finite
    vy_mps: Finite
    length_m: Positive = 5.0
    width_m: Positive = 2.0
    #: How fast its heading turns (rad/s, + to the left), as measured over the last step.
    yaw_rate_radps: Finite = 0.0


class EgoState(msgspec.Struct, frozen=True, array_like=True):
    """The controlled vehicle, world frame, with its kinematics (the planner's K condition).
    Decoding checks every float finite and the size > 0."""

    x_m: Finite
    y_m: Finite
    heading_rad: Finite
    speed_mps: Finite
    accel_mps2: Finite = 0.0
    yaw_rate_radps: Finite = 0.0
    steering_rad: Finite = 0.0
    length_m: Positive = 5.0
    width_m: Positive = 2.0


class LaneGeometry(msgspec.Struct, frozen=True, array_like=True):
    """A lane near the ego as a sampled centreline polyline (world frame, metres).

    ``centerline_xy`` holds the points packed as little-endian float64 ``x, y`` pairs
    (:meth:`from_points` packs them); :attr:`centerline` is the same as a read-only (M, 2)
    array. Packed, a scene's four lanes decode as four byte strings instead of ~170 msgpack
    pairs, which halves a scene's decode on every hop (docs/design/bus.md, "Scene payload").

    Decoding checks the width > 0, the speed limit finite and at least two points; that the
    points are whole and finite is checked by the :class:`SceneState` that carries the lane (a
    lane travels only inside a scene), and by :meth:`from_points` as it packs them.
    """

    id: str  # highway-env lane index "from>to#i"
    centerline_xy: PackedPoints
    width_m: Positive
    speed_limit_mps: Finite

    @classmethod
    def from_points(cls, id: str, points, width_m: float, speed_limit_mps: float) -> LaneGeometry:
        """A lane from its centreline points ((M, 2) array or sequence of ``(x, y)``)."""
        xy = np.asarray(points, dtype="<f8")
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ValueError(f"lane {id!r}: centreline must be (M, 2) points, got shape {xy.shape}")
        if xy.shape[0] < 2:
            raise ValueError(f"lane {id!r}: centreline needs >= 2 points, got {xy.shape[0]}")
        _check_finite(f"lane {id!r}", width_m, speed_limit_mps)
        if width_m <= 0:
            raise ValueError(f"lane {id!r}: width must be positive, got {width_m}")
        lane = cls(id=id, centerline_xy=xy.tobytes(), width_m=width_m, speed_limit_mps=speed_limit_mps)
        _check_centrelines([lane])
        return lane

    @property
    def centerline(self) -> np.ndarray:
        """The centreline points, (M, 2) float64, read-only (a view of the packed bytes)."""
        return np.frombuffer(self.centerline_xy, dtype="<f8").reshape(-1, 2)


class SceneState(msgspec.Struct, frozen=True):
    """Everything the planner needs for one 10 Hz cycle (produced by the sim).

    ``episode_id``: the episode this scene belongs to, drawn by the sim at each reset; a
    consumer that keeps state across scenes asks :class:`EpisodeTracker` whether it changed.
    ``ego_lane`` indexes ``lanes`` (the lane the ego is on, the Frenet reference);
    ``route_lanes`` indexes ``lanes`` along the navigation route, in order;
    ``target_*`` is the navigation target point; ``speed_min_mps``/``speed_max_mps`` the
    road's speed band used by the style-dependent speed cost.
    """

    scenario: str
    seed: int
    episode_id: EpisodeId
    step: int
    sim_time_s: Finite
    dt_s: Positive
    ego: EgoState
    agents: list[AgentState]
    lanes: list[LaneGeometry]
    ego_lane: NonNegative
    target_x_m: Finite
    target_y_m: Finite
    speed_min_mps: Positive
    speed_max_mps: Finite
    lane_index: NonNegative = 0  # index of the ego's lane among its side lanes (0 = first)
    lane_count: Annotated[int, msgspec.Meta(ge=1)] = 1
    crashed: bool = False
    on_road: bool = True
    vehicle: str = "ego"

    # The single-field rules are constraints, checked by the decoder in C; only the rules across
    # fields and the lanes' points are left to this one call.
    def __post_init__(self) -> None:
        if self.speed_max_mps < self.speed_min_mps:
            raise ValueError("SceneState speed band must satisfy 0 < min <= max")
        if self.lane_index >= self.lane_count:
            raise ValueError(
                f"SceneState lane_index {self.lane_index} / lane_count {self.lane_count} "
                "must satisfy 0 <= index < count"
            )
        if self.lanes:
            if self.ego_lane >= len(self.lanes):
                raise ValueError(f"SceneState.ego_lane {self.ego_lane} out of range")
            _check_centrelines(self.lanes)


class EpisodeTracker:
    """The one place that tells a new episode: the scene's ``episode_id`` differs from that of
    the scene seen before it. Step and sim time start over with each episode, but a consumer
    that missed scenes, or a sim that restarted, makes any rule built on them guess."""

    def __init__(self) -> None:
        #: the episode of the last scene seen; None before the first
        self.episode_id: str | None = None

    def is_new(self, scene: SceneState) -> bool:
        """Whether ``scene`` opens another episode than the last scene's (the first scene does);
        remembers its episode."""
        new = scene.episode_id != self.episode_id
        self.episode_id = scene.episode_id
        return new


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
