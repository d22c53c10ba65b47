"""What the scorer knows about the world in one planning cycle: :class:`ScoringContext`, built
from a scene in the ego frame, and the waypoint spacing every cost and the hard rule share.

Both :mod:`services.planner.scorer` and :mod:`services.planner.collision` read it; it imports
neither.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from services.common import geometry as geo
from services.common.contract.scene import SceneState
from services.planner.prediction import predict_agents

DT_S = 0.5  # waypoint spacing, seconds (docs/design/scorer.md, "The cost")

#: A vehicle reported with negative speed rolls back (highway-env's IDM cars reverse when stopped
#: nearer their leader than their standstill gap): it is predicted moving backwards at its speed, at
#: most this fast, since the reported speed spikes for a moment (docs/design/scorer.md, "Agent prediction").
ROLLBACK_MAX_MPS = 2.0
#: A car rolling back whose heading turns faster than this (rad/s) turns in place: its box is
#: predicted turning at its measured yaw rate, by at most ``TURN_MAX_RAD`` over the horizon, where it
#: goes along its lane without drifting sideways (:func:`predict_agents`), because highway-env's
#: lane keeping is unstable in reverse. A car going forwards keeps its heading: a lane changer
#: straightens up, and its lateral motion is already predicted (docs/design/scorer.md, "Agent prediction").
TURNING_MIN_RADPS = 0.05
TURN_MAX_RAD = 0.8


def rolling_back_share(speeds_mps: np.ndarray) -> np.ndarray:
    """(A,) the share of each agent's reported velocity it is predicted with: 1 when moving
    forwards, else at most ``ROLLBACK_MAX_MPS`` backwards."""
    back = np.maximum(-np.asarray(speeds_mps, dtype=float), 0.0)
    return np.where(back > ROLLBACK_MAX_MPS, ROLLBACK_MAX_MPS / np.maximum(back, 1e-9), 1.0)


@dataclasses.dataclass
class ScoringContext:
    """Everything the scorer needs about the world, in the ego frame of this cycle."""

    target: np.ndarray  # (2,) navigation target, metres
    reference: np.ndarray  # (M, 2) ego lane centreline: Frenet reference
    lanes: list[np.ndarray]  # each (M_i, 2) lane centreline
    lane_half_widths: np.ndarray  # (L,)
    agents_future: np.ndarray  # (A, T, 2) agent centres at the waypoint times
    agents_heading: np.ndarray  # (A,) heading in the ego frame, rad
    agents_length: np.ndarray  # (A,)
    agents_width: np.ndarray  # (A,)
    ego_length_m: float = 5.0
    ego_width_m: float = 2.0
    speed_min_mps: float = 20.0
    speed_max_mps: float = 30.0
    #: The agents now (A, 2) and their velocities (A, 2), the ego's speed and its lane's width: what
    #: the MOBIL gate of the escape candidates reads (``mobil``).
    agents_pos: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2)))
    agents_vel: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2)))
    ego_speed_mps: float = 0.0
    lane_width_m: float = 4.0
    #: The ego's measured longitudinal acceleration (m/s²): where a style's C_lon starts from.
    ego_accel_mps2: float = 0.0
    #: (A,) the yaw rate each agent's box turns at (rad/s; 0 unless it turns in place,
    #: ``TURNING_MIN_RADPS``). Empty: none turns.
    agents_yaw_rate: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))

    def agents_headings(self, dt_s: float = DT_S) -> np.ndarray:
        """(A, T) each agent's predicted heading at the waypoint times (ego frame, rad)."""
        t = dt_s * np.arange(1, self.agents_future.shape[1] + 1)
        if not self.agents_yaw_rate.any():  # none turns (the common case): no new array
            return np.broadcast_to(self.agents_heading[:, None], (len(self.agents_heading), len(t)))
        turn = np.clip(self.agents_yaw_rate[:, None] * t[None, :], -TURN_MAX_RAD, TURN_MAX_RAD)
        return self.agents_heading[:, None] + turn

    @classmethod
    def from_scene(cls, scene: SceneState, horizon: int = 6, dt_s: float = DT_S) -> ScoringContext:
        ego = scene.ego
        origin = np.array([ego.x_m, ego.y_m])
        heading = ego.heading_rad
        target = geo.world_to_ego(np.array([scene.target_x_m, scene.target_y_m]), origin, heading)
        # the lanes without the interior points of their straight stretches (the same lines; the
        # lane geometry below costs in proportion to the segments), all moved to the ego frame at once
        lanes = geo.drop_straight_points([lane.centerline for lane in scene.lanes])
        if lanes:
            moved = geo.world_to_ego(np.concatenate(lanes), origin, heading)
            lanes = np.split(moved, np.cumsum([len(lane) for lane in lanes])[:-1])
        if lanes:
            reference = lanes[scene.ego_lane]
        else:
            reference = np.array([[0.0, 0.0], [max(float(np.linalg.norm(target)), 1.0), 0.0]])
        times = dt_s * np.arange(1, horizon + 1)  # (T,)
        half_widths = np.array([lane.width_m / 2 for lane in scene.lanes])
        if scene.agents:
            pos = geo.world_to_ego(np.array([[a.x_m, a.y_m] for a in scene.agents]), origin, heading)
            motion = np.array([(a.vx_mps, a.vy_mps, a.speed_mps) for a in scene.agents])
            vel = motion[:, :2] * rolling_back_share(motion[:, 2])[:, None]
            vel = vel @ geo.rotation(heading)  # world -> ego frame (row vectors)
            yaw_rate = np.array([a.yaw_rate_radps for a in scene.agents])
            turning = (motion[:, 2] < 0.0) & (np.abs(yaw_rate) > TURNING_MIN_RADPS)
            agents_yaw_rate = np.where(turning, yaw_rate, 0.0)
            agents_future = predict_agents(pos, vel, lanes, times, turning)
            agents_heading = np.array([a.heading_rad for a in scene.agents]) - heading
            agents_length = np.array([a.length_m for a in scene.agents])
            agents_width = np.array([a.width_m for a in scene.agents])
        else:
            agents_future = np.zeros((0, horizon, 2))
            agents_heading = agents_length = agents_width = agents_yaw_rate = np.zeros(0)
            pos = vel = np.zeros((0, 2))
        return cls(
            target=target,
            reference=reference,
            lanes=lanes,
            lane_half_widths=half_widths,
            agents_future=agents_future,
            agents_heading=agents_heading,
            agents_length=agents_length,
            agents_width=agents_width,
            ego_length_m=ego.length_m,
            ego_width_m=ego.width_m,
            speed_min_mps=scene.speed_min_mps,
            speed_max_mps=scene.speed_max_mps,
            agents_pos=pos,
            agents_vel=vel,
            ego_speed_mps=ego.speed_mps,
            lane_width_m=scene.lanes[scene.ego_lane].width_m if scene.lanes else 4.0,
            ego_accel_mps2=ego.accel_mps2,
            agents_yaw_rate=agents_yaw_rate,
        )
