"""Scene recipes of the few-shot builder: per scene kind, a scenario preset with overrides, a
warm-up window of expert driving and an acceptance test on the scene (:data:`RECIPES`;
:mod:`services.eval.fewshot_build` drives them).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from services.common.contract.scene import SceneState
from services.common.geometry import project_to_polyline, world_to_ego
from services.style.facts import SceneFacts

# Acceptance thresholds of the recipes (metres, m/s).
FREE_AHEAD_M = 60.0  # free road: no vehicle (any lane) this far ahead, bumper to bumper
SLOW_LEADER_GAP_M = 40.0  # slow leader: gap below this ...
SLOW_LEADER_CLOSING_MPS = 3.0  # ... and the leader slower than the ego by more than this
DENSE_MIN_VEHICLES = 6  # dense: at least this many vehicles within 50 m ...
DENSE_MAX_GAP_M = 30.0  # ... and a leader closer than this
CUT_IN_AHEAD_M = 40.0  # cut-in: the vehicle is at most this far ahead (bumper to bumper)
CUT_IN_LATERAL_MPS = 0.4  # ... and moves towards the ego lane faster than this
MERGE_RAMP_RADIUS_M = 70.0  # merge: the ramp vehicle within this distance of the ego ...
MERGE_ZONE_X_M = (80.0, 320.0)  # ... while the ego is in this stretch (world x)
ROUNDABOUT_RADIUS_M = 45.0  # roundabout: ego within this distance of the ring centre ...
ROUNDABOUT_NEAR_M = 30.0  # ... with another vehicle this close


class Probe:
    """Per-episode state an acceptance test may keep (previous lateral offsets)."""

    def __init__(self) -> None:
        self.prev_lateral: dict[int, float] = {}
        self.prev_lane: str | None = None


def _frenet(scene: SceneState) -> tuple[np.ndarray, np.ndarray, float, float, float]:
    """Agents' (s - s_ego) and l on the ego lane, the lane width and the ego's s, l."""
    lane = scene.lanes[scene.ego_lane]
    poly = np.asarray(lane.centerline, dtype=float)  # (M, 2) world, metres
    s_ego, l_ego = project_to_polyline(np.array([scene.ego.x_m, scene.ego.y_m]), poly)
    xy = np.array([[a.x_m, a.y_m] for a in scene.agents]).reshape(-1, 2)  # (N, 2)
    if len(xy):
        s, l_ = project_to_polyline(xy, poly)
    else:
        s, l_ = np.zeros(0), np.zeros(0)
    ds = np.asarray(s) - float(s_ego)  # (N,) metres along the lane, positive ahead
    return ds, np.asarray(l_), float(lane.width_m), float(s_ego), float(l_ego)


def _bumper_gap(ds: float, agent_length_m: float, ego_length_m: float) -> float:
    return ds - (agent_length_m + ego_length_m) / 2.0


def accept_free_road(sim: Any, scene: SceneState, facts: SceneFacts, probe: Probe) -> bool:
    """No vehicle in any lane within FREE_AHEAD_M ahead; at most one within 50 m."""
    if facts.n_vehicles_50m > 1:
        return False
    if not scene.agents:
        return True
    xy = np.array([[a.x_m, a.y_m] for a in scene.agents])  # (N, 2) world
    rel = world_to_ego(xy, np.array([scene.ego.x_m, scene.ego.y_m]), scene.ego.heading_rad)
    lengths = np.array([a.length_m for a in scene.agents])
    gap = rel[:, 0] - (lengths + scene.ego.length_m) / 2.0  # bumper to bumper, metres
    return not np.any((rel[:, 0] > 0) & (gap < FREE_AHEAD_M))


def accept_dense(sim: Any, scene: SceneState, facts: SceneFacts, probe: Probe) -> bool:
    gap = facts.nearest_ahead_gap_m
    return facts.n_vehicles_50m >= DENSE_MIN_VEHICLES and gap is not None and gap < DENSE_MAX_GAP_M


def accept_slow_leader(sim: Any, scene: SceneState, facts: SceneFacts, probe: Probe) -> bool:
    gap, rel = facts.nearest_ahead_gap_m, facts.nearest_ahead_rel_speed_mps
    return (gap is not None and rel is not None and gap < SLOW_LEADER_GAP_M
            and rel < -SLOW_LEADER_CLOSING_MPS)


def accept_cut_in(sim: Any, scene: SceneState, facts: SceneFacts, probe: Probe) -> bool:
    """A vehicle ahead in a neighbour lane moving laterally towards the ego lane.

    Lateral speed is the change of the agent's offset ``l`` from the ego lane's centreline
    over one step; the test needs the same ego lane (and a steady ego) on both steps.
    """
    if not scene.lanes or not scene.agents:
        probe.prev_lateral.clear()
        return False
    lane_id = scene.lanes[scene.ego_lane].id
    ds, lat, width, _, l_ego = _frenet(scene)
    current = {a.id: float(lat[i]) for i, a in enumerate(scene.agents)}
    previous = probe.prev_lateral if probe.prev_lane == lane_id else {}
    probe.prev_lateral, probe.prev_lane = current, lane_id
    if abs(l_ego) > 0.25 * width:  # the ego itself is changing lanes
        return False
    for i, agent in enumerate(scene.agents):
        if agent.id not in previous:
            continue
        gap = _bumper_gap(float(ds[i]), agent.length_m, scene.ego.length_m)
        offset = abs(current[agent.id])
        v_towards = (abs(previous[agent.id]) - offset) / scene.dt_s
        if (0.0 < gap <= CUT_IN_AHEAD_M and 0.3 * width <= offset < 1.5 * width
                and v_towards > CUT_IN_LATERAL_MPS):
            return True
    return False


def accept_merge(sim: Any, scene: SceneState, facts: SceneFacts, probe: Probe) -> bool:
    """The ego in the merge stretch with a vehicle on the ramp (or its converging lane) near."""
    ego = sim.ego_vehicle
    if not MERGE_ZONE_X_M[0] <= float(ego.position[0]) <= MERGE_ZONE_X_M[1]:
        return False
    for vehicle in sim.unwrapped.road.vehicles:
        if vehicle is ego:
            continue
        on_ramp = vehicle.lane_index[0] in ("j", "k") or tuple(vehicle.lane_index) == ("b", "c", 2)
        if on_ramp and np.linalg.norm(vehicle.position - ego.position) <= MERGE_RAMP_RADIUS_M:
            return True
    return False


def accept_roundabout(sim: Any, scene: SceneState, facts: SceneFacts, probe: Probe) -> bool:
    """The ego near the ring (centre at the origin) with another vehicle close by."""
    ego_xy = np.array([scene.ego.x_m, scene.ego.y_m])
    if np.linalg.norm(ego_xy) > ROUNDABOUT_RADIUS_M or not scene.agents:
        return False
    xy = np.array([[a.x_m, a.y_m] for a in scene.agents])
    return bool(np.min(np.linalg.norm(xy - ego_xy, axis=1)) <= ROUNDABOUT_NEAR_M)


Accept = Callable[[Any, SceneState, SceneFacts, Probe], bool]


@dataclasses.dataclass(frozen=True)
class Recipe:
    """How to find scenes of one kind.

    Per seed the warm-up is drawn uniformly from ``warmup_steps`` (inclusive, seeded by the
    seed); the scene is accepted at the first step >= warm-up that passes ``accept``, up to
    ``last_step``.
    """

    kind: str
    description: str
    scenario: str
    overrides: dict[str, Any]
    warmup_steps: tuple[int, int]
    last_step: int
    accept: Accept


RECIPES: dict[str, Recipe] = {
    r.kind: r
    for r in (
        Recipe("free-road", f"no vehicle within {FREE_AHEAD_M:g} m ahead in any lane, at most "
               "one within 50 m",
               "highway-4-2.0", {"vehicles_density": 0.3, "vehicles_count": 3},
               (0, 12), 150, accept_free_road),
        Recipe("dense", f">= {DENSE_MIN_VEHICLES} vehicles within 50 m and a leader closer "
               f"than {DENSE_MAX_GAP_M:g} m", "highway-5-3.0", {}, (15, 100), 160, accept_dense),
        Recipe("slow-leader", f"leader closer than {SLOW_LEADER_GAP_M:g} m and slower than the "
               f"ego by > {SLOW_LEADER_CLOSING_MPS:g} m/s", "highway-4-2.0", {},
               (0, 40), 150, accept_slow_leader),
        Recipe("cut-in", f"a vehicle <= {CUT_IN_AHEAD_M:g} m ahead in a neighbour lane moving "
               f"towards the ego lane at > {CUT_IN_LATERAL_MPS:g} m/s", "highway-5-2.5", {},
               (5, 60), 200, accept_cut_in),
        Recipe("merge", f"ego in the merge stretch (x {MERGE_ZONE_X_M[0]:g}-"
               f"{MERGE_ZONE_X_M[1]:g} m), the ramp vehicle within {MERGE_RAMP_RADIUS_M:g} m",
               "merge", {}, (20, 110), 180, accept_merge),
        Recipe("roundabout", f"ego within {ROUNDABOUT_RADIUS_M:g} m of the ring centre, another "
               f"vehicle within {ROUNDABOUT_NEAR_M:g} m", "roundabout", {}, (3, 30), 100,
               accept_roundabout),
    )
}
KINDS: tuple[str, ...] = tuple(RECIPES)
