"""The sim's loop on the bus: the scene of each step, the control that answers it, and the
summary at the end of an episode (frames and units: :mod:`services.common.contract`).

The scene, decoded at 10 Hz by every service, keeps its per-agent and per-lane work in C: its
agents, ego and lanes are ``array_like`` (fields by position) with constrained floats, and lane
points are packed bytes (docs/design/bus.md, "Scene payload"). Each scene names its episode; a
consumer asks :class:`EpisodeTracker` whether a new one began (docs/design/bus.md, "Episodes").
"""

from __future__ import annotations

import math
import secrets
import sys
from typing import Annotated

import msgspec
import numpy as np

from services.common.contract.checks import Finite, NonNegative, Positive, check_finite

#: Bytes of one packed (x, y) float64 point.
_POINT_BYTES = 16


def _packed_floats(data: bytes):
    """The little-endian float64s packed in ``data``, as a sequence (no copy on little-endian)."""
    if sys.byteorder == "little":
        return memoryview(data).cast("d")
    return np.frombuffer(data, dtype="<f8").tolist()


#: A lane centreline: at least two packed (x, y) float64 points. That they are whole points and
#: finite is checked by the scene that carries the lanes (:func:`_check_centrelines`), in one pass.
PackedPoints = Annotated[bytes, msgspec.Meta(min_length=2 * _POINT_BYTES)]


#: An episode's id: 1 to 64 ASCII letters, digits, ``.``, ``_`` or ``-`` (the sim draws 16 hex
#: digits, :func:`new_episode_id`).
EpisodeId = Annotated[str, msgspec.Meta(pattern=r"^[0-9A-Za-z._-]{1,64}\Z")]
#: An episode id, or "" where none is stated.
OptionalEpisodeId = Annotated[str, msgspec.Meta(pattern=r"^[0-9A-Za-z._-]{0,64}\Z")]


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
        check_finite(f"lane {lane.id!r} centreline", *_packed_floats(lane.centerline_xy))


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
        check_finite(f"lane {id!r}", width_m, speed_limit_mps)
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


class Control(msgspec.Struct, frozen=True):
    """Actuation for one sim step: answers the scene of ``step``.

    ``plan_age_s``: in real-time mode, the age (sim s) of the plan the tracker followed, made for
    an earlier scene and shifted to this one (0 in lockstep: the plan of this very scene).
    ``stale_plan``: the planner had no plan of this episode yet, or only one older than its bound
    (a fault), and brakes along the lane instead (``planner.realtime``). ``episode_id``: the
    episode of the scene it answers (the planner service stamps it), so that a late answer to an
    episode's last scene is told from a control for a step the sim has not reached.
    """

    step: int
    accel_mps2: float
    steering_rad: float
    fallback: bool = False  # True when produced by a safety fallback, not the planner
    plan_age_s: float = 0.0
    stale_plan: bool = False
    episode_id: OptionalEpisodeId = ""  # the answered scene's; "" where none is stated (in process)

    def __post_init__(self) -> None:
        check_finite("Control", self.accel_mps2, self.steering_rad, self.plan_age_s)


class EpisodeSummary(msgspec.Struct, frozen=True):
    """Outcome of one closed-loop episode (sim, once at its end).

    ``reason``: why it ended, e.g. ``"crashed"``, ``"time_limit"``, ``"offroad"``, ``"stopped"``.
    ``control_age_ms``: per step whose control arrived, scene published → its control received
    (wall clock, at the sim). ``plan_age_s``: per such step, the age of the plan that control
    followed (``Control.plan_age_s``). ``stale_plans``: steps whose control braked along the
    fallback for want of a fresh plan (``Control.stale_plan``). ``sim_overruns``: real time, steps
    whose scene the sim itself published too late to leave the planner ``--answer-grace-s`` before
    the tick (its own step, scene and camera took most of a period); it then waits that long.
    ``refused``: what the sim turned away this episode, by reason: ``control_ahead`` (a control
    for a step not yet published: no planner sends one), ``control_stale`` (an answer to an
    earlier step, e.g. to a re-sent scene: normal), ``control_<drop kind>`` (failed to decode).
    """

    scenario: str
    seed: int
    steps: int
    sim_time_s: float
    crashed: bool
    offroad: bool
    deadline_misses: int
    reason: str
    control_age_ms: list[float] = msgspec.field(default_factory=list)
    plan_age_s: list[float] = msgspec.field(default_factory=list)
    stale_plans: int = 0
    sim_overruns: int = 0
    refused: dict[str, int] = msgspec.field(default_factory=dict)

    def __post_init__(self) -> None:
        check_finite("EpisodeSummary.sim_time_s", self.sim_time_s, *self.control_age_ms, *self.plan_age_s)
        if self.steps < 0 or self.deadline_misses < 0 or self.stale_plans < 0:
            raise ValueError("EpisodeSummary counts must be non-negative")
