"""highway-env adapter: scenario → environment, SceneState extraction, Control application.

This is pure logic (no bus). The sim service wraps it; the in-process evaluation runner and
the data collector use it directly, so the bus and the in-process paths drive the very same
code.
"""

from __future__ import annotations

import dataclasses
import logging
import math

import cv2
import numpy as np
from highway_env.envs.highway_env import HighwayEnv
from highway_env.envs.merge_env import MergeEnv
from highway_env.envs.roundabout_env import RoundaboutEnv
from highway_env.road.lane import StraightLane
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.graphics import VehicleGraphics

from services.common.geometry import point_along_polyline
from services.common.contract.scene import (
    AgentState, Control, EgoState, LaneGeometry, SceneState, new_episode_id,
)
from services.sim import traffic, zones
from services.sim.scenarios import Scenario, get_scenario

log = logging.getLogger(__name__)

#: Agents further than this from the ego are not reported.
AGENT_RADIUS_M = 100.0
MAX_AGENTS = 16
#: Lane centrelines are sampled every LANE_STEP_M over [-LANE_BEHIND_M, +LANE_AHEAD_M].
LANE_STEP_M = 4.0
LANE_BEHIND_M = 30.0
LANE_AHEAD_M = 130.0
#: The navigation target lies this many seconds ahead at v_max along the route.
TARGET_HORIZON_S = 3.0
TARGET_MIN_DISTANCE_M = 15.0
JPEG_QUALITY = 85


@dataclasses.dataclass(frozen=True)
class ExpertParams:
    """Behaviour of the IDM/MOBIL expert ego (varied during data collection)."""

    target_speed_mps: float | None = None  # None: top of the speed band
    politeness: float = 0.0
    time_wanted_s: float = 1.5
    enable_lane_change: bool = True


def _without_rewards(env_class: type) -> type:
    """highway-env's merge/roundabout rewards assume discrete actions and fail on a
    continuous one; we never use rewards, so every env gets a no-op reward."""

    class Env(env_class):
        def _reward(self, action) -> float:
            return 0.0

        def _rewards(self, action) -> dict[str, float]:
            return {}

    Env.__name__ = env_class.__name__
    return Env


ENV_CLASSES: dict[str, type] = {
    "highway-v0": _without_rewards(HighwayEnv),
    "merge-v0": _without_rewards(MergeEnv),
    "roundabout-v0": _without_rewards(RoundaboutEnv),
}


def _centreline(lane, s: np.ndarray) -> np.ndarray:
    """``lane.position(s_i, 0.0)`` for each ``s_i`` (M, 2): a straight lane's in one array operation
    (the same arithmetic in the same order, so the same floats), any other lane's point by point."""
    if type(lane) is StraightLane:
        return lane.start + s[:, None] * lane.direction + 0.0 * lane.direction_lateral
    return np.array([lane.position(s_i, 0.0) for s_i in s])


def _lane_id(index: tuple[str, str, int]) -> str:
    return f"{index[0]}>{index[1]}#{index[2]}"


class HighwaySim:
    """One highway-env episode with our conventions (10 Hz, continuous actions).

    ``expert=True`` replaces the ego with highway-env's IDM/MOBIL vehicle; controls passed
    to :meth:`step` are then ignored. The traffic steps with :mod:`services.sim.traffic` (the same
    results, faster) unless ``reference_sim`` (default: ``$COMDRIVE_REFERENCE_SIM``) asks for
    highway-env's own code.
    """

    def __init__(
        self,
        scenario: Scenario | str,
        seed: int,
        expert: bool = False,
        expert_params: ExpertParams | None = None,
        render: bool = True,
        reference_sim: bool | None = None,
    ) -> None:
        self.reference_sim = traffic.reference_requested() if reference_sim is None else bool(reference_sim)
        self.scenario = get_scenario(scenario) if isinstance(scenario, str) else scenario
        self.seed = int(seed)
        self.expert = expert
        self.expert_params = expert_params or ExpertParams()
        self.env = ENV_CLASSES[self.scenario.env_id](
            config=self.scenario.env_config(),
            render_mode="rgb_array" if render else None,
        )
        self.dt_s = 1.0 / self.env.unwrapped.config["policy_frequency"]
        self.duration_s = float(self.env.unwrapped.config["duration"])
        self.step_index = 0
        #: the id stamped on this episode's scenes, drawn anew by every reset
        self.episode_id = new_episode_id()
        self.terminated = False
        self.truncated = False
        self._agent_ids: dict[int, int] = {}
        self._prev_speed = 0.0
        self._accel = 0.0
        #: Every vehicle's yaw rate (rad/s) over the last step, the ego's too, by ``id(vehicle)``.
        self._yaw_rates: dict[int, float] = {}
        self._last_control = Control(step=0, accel_mps2=0.0, steering_rad=0.0)
        self._zone: zones.ActiveZone | None = None

    # ------------------------------------------------------------------ lifecycle
    def reset(self) -> SceneState:
        self.env.reset(seed=self.seed)
        self._skip_observation()
        self._zone = zones.populate(self.unwrapped, self.scenario.zone, self.seed) if self.scenario.zone else None
        if not self.reference_sim:
            traffic.install(self.unwrapped.road)
        self.step_index = 0
        self.episode_id = new_episode_id()
        self.terminated = False
        self.truncated = False
        self._agent_ids.clear()
        if self.expert:
            self._install_expert()
        ego = self.ego_vehicle
        # the camera shows the ego in highway-env's ego green whatever drives it (with
        # continuous actions it would be drawn yellow like traffic; the style backends and
        # the few-shot images rely on finding it by colour)
        ego.color = VehicleGraphics.EGO_COLOR
        self._prev_speed = float(ego.speed)
        self._accel = 0.0
        self._yaw_rates = {}
        return self.scene()

    def close(self) -> None:
        self.env.close()

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated

    @property
    def unwrapped(self):
        return self.env.unwrapped

    @property
    def ego_vehicle(self):
        return self.unwrapped.vehicle

    @property
    def sim_time_s(self) -> float:
        return self.step_index * self.dt_s

    def context(self) -> str:
        """The part of the road the ego is in now (``free`` / ``dense`` on a road with a slow zone,
        :mod:`services.sim.zones`), "" on a road without parts."""
        return zones.context(self._zone, self.ego_vehicle)

    def _install_expert(self) -> None:
        env = self.unwrapped
        old = env.vehicle
        params = self.expert_params
        v_max = self.scenario.speed_band_mps[1]
        target_speed = params.target_speed_mps or v_max
        route = None
        if self.scenario.destination is not None:
            start = old.lane_index[1]
            nodes = env.road.network.shortest_path(start, self.scenario.destination)
            route = [old.lane_index] + [(nodes[i], nodes[i + 1], None) for i in range(len(nodes) - 1)]
        expert = IDMVehicle(
            env.road,
            old.position.copy(),
            heading=old.heading,
            speed=old.speed,
            target_speed=target_speed,
            route=route,
            enable_lane_change=params.enable_lane_change,
        )
        expert.POLITENESS = params.politeness
        expert.TIME_WANTED = params.time_wanted_s
        env.road.vehicles[env.road.vehicles.index(old)] = expert
        env.controlled_vehicles[0] = expert
        env.action_type.controlled_vehicle = expert

    def _skip_observation(self) -> None:
        """highway-env computes its own observation (a pandas table of the nearest vehicles) in
        every step; the adapter builds the SceneState itself and drops it, and it cost about a
        quarter of a step. The observation type is made anew by every reset, so this runs after
        each: ``observe`` then returns zeros of the observation space (reading the road has no
        side effect: the traffic moves exactly as before)."""
        obs_type = self.unwrapped.observation_type
        space = obs_type.space()
        blank = np.zeros(space.shape, dtype=space.dtype)
        obs_type.observe = lambda: blank

    # ------------------------------------------------------------------ stepping
    def step(self, control: Control | None) -> SceneState:
        """Apply ``control`` for one 0.1 s step (ignored in expert mode)."""
        if self.done:
            raise RuntimeError("episode is over; call reset()")
        if control is not None:
            self._last_control = control
        action = self.control_to_action(self._last_control)
        if self._zone is not None:
            zones.pace(self.unwrapped.road, self.ego_vehicle, self._zone)
        headings = {id(v): float(v.heading) for v in self.unwrapped.road.vehicles}
        _, _, terminated, truncated, _ = self.env.step(action)
        self._yaw_rates = {
            id(v): math.remainder(float(v.heading) - headings[id(v)], 2 * math.pi) / self.dt_s
            for v in self.unwrapped.road.vehicles if id(v) in headings
        }
        self.step_index += 1
        self.terminated = bool(terminated)
        self.truncated = bool(truncated) or self.sim_time_s >= self.duration_s - 1e-9
        ego = self.ego_vehicle
        self._accel = (float(ego.speed) - self._prev_speed) / self.dt_s
        self._prev_speed = float(ego.speed)
        return self.scene()

    def control_to_action(self, control: Control) -> np.ndarray:
        """Map a Control (m/s², rad) to highway-env's normalised continuous action."""
        action_type = self.unwrapped.action_type
        a_lo, a_hi = action_type.acceleration_range
        s_lo, s_hi = action_type.steering_range
        accel = float(np.clip(control.accel_mps2, a_lo, a_hi))
        steer = float(np.clip(control.steering_rad, s_lo, s_hi))
        return np.array(
            [
                2.0 * (accel - a_lo) / (a_hi - a_lo) - 1.0,
                2.0 * (steer - s_lo) / (s_hi - s_lo) - 1.0,
            ],
            dtype=np.float32,
        )

    # ------------------------------------------------------------------ scene
    def _agent_id(self, vehicle) -> int:
        key = id(vehicle)
        if key not in self._agent_ids:
            self._agent_ids[key] = len(self._agent_ids) + 1
        return self._agent_ids[key]

    def _lanes_near(self, position: np.ndarray) -> tuple[list[LaneGeometry], list[tuple]]:
        network = self.unwrapped.road.network
        lanes: list[LaneGeometry] = []
        indices: list[tuple] = []
        for from_node, tos in network.graph.items():
            for to_node, lane_list in tos.items():
                for i, lane in enumerate(lane_list):
                    s0, _ = lane.local_coordinates(position)
                    s_lo = max(0.0, s0 - LANE_BEHIND_M)
                    s_hi = min(lane.length, s0 + LANE_AHEAD_M)
                    if s_hi - s_lo < 1.0:
                        s_lo, s_hi = 0.0, lane.length
                    n = max(int(math.ceil((s_hi - s_lo) / LANE_STEP_M)), 1)
                    samples = _centreline(lane, np.linspace(s_lo, s_hi, n + 1))
                    dist = np.linalg.norm(samples - position, axis=1)
                    if dist.min() > AGENT_RADIUS_M:
                        continue
                    keep = dist <= LANE_AHEAD_M + 10.0
                    if keep.sum() < 2:
                        continue
                    samples = samples[keep]
                    lanes.append(
                        LaneGeometry.from_points(
                            id=_lane_id((from_node, to_node, i)),
                            points=samples,
                            width_m=float(lane.width_at(s0)),
                            speed_limit_mps=float(lane.speed_limit or 20.0),
                        )
                    )
                    indices.append((from_node, to_node, i))
        return lanes, indices

    def _target_point(self) -> np.ndarray:
        """Navigation target: TARGET_HORIZON_S at v_max ahead along the ego's route."""
        env = self.unwrapped
        ego = self.ego_vehicle
        network = env.road.network
        distance = max(self.scenario.speed_band_mps[1] * TARGET_HORIZON_S, TARGET_MIN_DISTANCE_M)
        lane_index = ego.lane_index
        lane = network.get_lane(lane_index)
        s, _ = lane.local_coordinates(ego.position)
        route = self._route_nodes()
        remaining = s + distance
        for _ in range(32):
            if remaining <= lane.length:
                break
            remaining -= lane.length
            next_index = network.next_lane(lane_index, route=route, position=ego.position)
            if next_index == lane_index:
                break
            lane_index = next_index
            lane = network.get_lane(lane_index)
        return np.asarray(lane.position(remaining, 0.0), dtype=float)

    def _route_nodes(self):
        if self.scenario.destination is None:
            return None
        ego = self.ego_vehicle
        network = self.unwrapped.road.network
        start = ego.lane_index[1]
        if start == self.scenario.destination:
            return None
        nodes = network.shortest_path(start, self.scenario.destination)
        if not nodes:
            return None
        return [ego.lane_index] + [(nodes[i], nodes[i + 1], None) for i in range(len(nodes) - 1)]

    def scene(self) -> SceneState:
        """The SceneState of the current step."""
        env = self.unwrapped
        ego = self.ego_vehicle
        pos = np.asarray(ego.position, dtype=float)
        agents: list[tuple[float, AgentState]] = []
        for vehicle in env.road.vehicles:
            if vehicle is ego:
                continue
            d = float(np.linalg.norm(vehicle.position - pos))
            if d > AGENT_RADIUS_M:
                continue
            vel = vehicle.velocity
            agents.append(
                (
                    d,
                    AgentState(
                        id=self._agent_id(vehicle),
                        x_m=float(vehicle.position[0]),
                        y_m=float(vehicle.position[1]),
                        heading_rad=float(vehicle.heading),
                        speed_mps=float(vehicle.speed),
                        vx_mps=float(vel[0]),
                        vy_mps=float(vel[1]),
                        length_m=float(vehicle.LENGTH),
                        width_m=float(vehicle.WIDTH),
                        yaw_rate_radps=self._yaw_rates.get(id(vehicle), 0.0),
                    ),
                )
            )
        agents.sort(key=lambda item: item[0])
        lanes, indices = self._lanes_near(pos)
        ego_lane = indices.index(tuple(ego.lane_index)) if tuple(ego.lane_index) in indices else 0
        side_lanes = env.road.network.all_side_lanes(ego.lane_index)
        target = self._target_point()
        v_min, v_max = self.scenario.speed_band_mps
        return SceneState(
            scenario=self.scenario.name,
            seed=self.seed,
            episode_id=self.episode_id,
            step=self.step_index,
            sim_time_s=self.sim_time_s,
            dt_s=self.dt_s,
            ego=EgoState(
                x_m=float(pos[0]),
                y_m=float(pos[1]),
                heading_rad=float(ego.heading),
                speed_mps=float(ego.speed),
                accel_mps2=float(self._accel),
                yaw_rate_radps=self._yaw_rates.get(id(ego), 0.0),
                steering_rad=float(ego.action.get("steering", 0.0)),
                length_m=float(ego.LENGTH),
                width_m=float(ego.WIDTH),
            ),
            agents=[agent for _, agent in agents[:MAX_AGENTS]],
            lanes=lanes,
            ego_lane=ego_lane,
            target_x_m=float(target[0]),
            target_y_m=float(target[1]),
            speed_min_mps=v_min,
            speed_max_mps=v_max,
            lane_index=int(ego.lane_index[2]),
            lane_count=len(side_lanes),
            crashed=bool(ego.crashed),
            on_road=bool(ego.on_road),
        )

    def agent_positions(self) -> dict[int, tuple[float, float, float]]:
        """All other vehicles' (x, y, heading) by agent id (for ground-truth futures)."""
        ego = self.ego_vehicle
        return {
            self._agent_id(v): (float(v.position[0]), float(v.position[1]), float(v.heading))
            for v in self.unwrapped.road.vehicles
            if v is not ego
        }

    # ------------------------------------------------------------------ camera
    def camera_rgb(self) -> np.ndarray:
        """The current frame as an (H, W, 3) uint8 RGB array."""
        frame = self.env.render()
        if frame is None:
            raise RuntimeError("rendering is disabled for this sim (render=False)")
        return np.asarray(frame, dtype=np.uint8)

    def camera_jpeg(self, size_px: int | None = None) -> bytes:
        """The current frame as a JPEG (560x560 by default)."""
        rgb = self.camera_rgb()
        if size_px is not None and rgb.shape[:2] != (size_px, size_px):
            rgb = cv2.resize(rgb, (size_px, size_px), interpolation=cv2.INTER_AREA)
        ok, buf = cv2.imencode(
            ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
        )
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        return buf.tobytes()


def route_polyline(scene: SceneState) -> np.ndarray:
    """The ego lane's centreline, world frame (M, 2): the Frenet reference of the scorer."""
    if not scene.lanes:
        return np.array([[scene.ego.x_m, scene.ego.y_m], [scene.target_x_m, scene.target_y_m]])
    return np.asarray(scene.lanes[scene.ego_lane].centerline, dtype=float)


__all__ = ["ExpertParams", "HighwaySim", "route_polyline", "point_along_polyline"]
