"""Scene facts: the few numbers about the ego's surroundings that the style prompt states.

:class:`SceneFacts` is computed from a :class:`services.common.contract.scene.SceneState` by
:func:`facts_from_scene`, rendered into the question template, stored with every few-shot
example and compared by :func:`services.style.fewshot.select_examples`.

Geometry: every agent is projected onto the ego lane's centreline (Frenet ``s`` along it,
``l`` lateral, positive towards higher lane indices, i.e. to the ego's right on highway-env
roads). An agent is *in the ego lane* when ``|l| < width/2``, in the left (right) neighbour lane
when ``-1.5 w < l <= -0.5 w`` (``0.5 w <= l < 1.5 w``). Gaps are bumper to bumper along ``s``.
"""

from __future__ import annotations

import logging
import math
from typing import Literal

import msgspec
import numpy as np

from services.common.geometry import project_to_polyline, world_to_ego
from services.common.contract.scene import SceneState

log = logging.getLogger(__name__)

ScenarioKind = Literal["highway", "merge", "roundabout"]
SCENARIO_KINDS: tuple[str, ...] = ("highway", "merge", "roundabout")

#: Radius for ``n_vehicles_50m`` (metres, centre to centre).
COUNT_RADIUS_M = 50.0
#: Gaps are searched up to this distance; farther vehicles count as "none" (metres).
GAP_HORIZON_M = 100.0
#: A neighbour lane is free when no vehicle overlaps ``[-FREE_BEHIND_M, +FREE_AHEAD_M]``
#: around the ego along the lane (bumper to bumper, metres).
FREE_BEHIND_M = 10.0
FREE_AHEAD_M = 15.0


class SceneFacts(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """What the style prompt says about the scene (all distances metres, speeds m/s).

    ``nearest_*_gap_m`` is ``None`` when no vehicle is within :data:`GAP_HORIZON_M` in the
    ego lane; ``nearest_ahead_rel_speed_mps`` is the leader's speed minus the ego's along the
    lane (negative: closing in), ``None`` without a leader. ``left_lane_free`` /
    ``right_lane_free`` are ``False`` when that lane does not exist.
    """

    kind: ScenarioKind
    speed_mps: float
    lane_index: int
    lane_count: int
    n_vehicles_50m: int
    nearest_ahead_gap_m: float | None
    nearest_ahead_rel_speed_mps: float | None
    nearest_behind_gap_m: float | None
    left_lane_free: bool
    right_lane_free: bool
    speed_min_mps: float
    speed_max_mps: float

    def __post_init__(self) -> None:
        for name in (
            "speed_mps", "nearest_ahead_gap_m", "nearest_ahead_rel_speed_mps",
            "nearest_behind_gap_m", "speed_min_mps", "speed_max_mps",
        ):
            value = getattr(self, name)
            if value is not None and not math.isfinite(value):
                raise ValueError(f"SceneFacts.{name} must be finite, got {value!r}")
        if self.lane_count < 1 or not 0 <= self.lane_index < self.lane_count:
            raise ValueError(
                f"SceneFacts lane_index {self.lane_index} / lane_count {self.lane_count} "
                "inconsistent"
            )
        if self.n_vehicles_50m < 0:
            raise ValueError(f"SceneFacts.n_vehicles_50m negative: {self.n_vehicles_50m}")
        if not 0 < self.speed_min_mps <= self.speed_max_mps:
            raise ValueError("SceneFacts speed band must satisfy 0 < min <= max")

    def to_dict(self) -> dict[str, object]:
        """Plain dict (JSON-ready), field order as declared."""
        return msgspec.structs.asdict(self)


def scenario_kind(scenario: str) -> ScenarioKind:
    """Map a scenario id such as ``"highway-v0"`` or ``"merge-v0"`` to its kind."""
    name = scenario.lower()
    for kind in ("roundabout", "merge", "highway"):
        if kind in name:
            return kind  # type: ignore[return-value]
    raise ValueError(
        f"scenario {scenario!r} is not a known kind (valid: {', '.join(SCENARIO_KINDS)})"
    )


def _tangent_heading(polyline: np.ndarray, s_m: float) -> float:
    """Heading (rad) of the polyline segment containing arc length ``s_m`` (clamped)."""
    seg = np.diff(polyline, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    i = int(np.clip(np.searchsorted(cum, s_m, side="right") - 1, 0, len(seg) - 1))
    return float(math.atan2(seg[i, 1], seg[i, 0]))


def facts_from_scene(scene: SceneState) -> SceneFacts:
    """Compute :class:`SceneFacts` from one scene (world frame, see module docstring)."""
    ego = scene.ego
    ego_xy = np.array([ego.x_m, ego.y_m])
    agents = scene.agents
    n_agents = len(agents)

    if n_agents:
        agent_xy = np.array([[a.x_m, a.y_m] for a in agents])  # (N, 2) world, metres
        rel_ego = world_to_ego(agent_xy, ego_xy, ego.heading_rad)  # (N, 2) ego frame
        n_50 = int(np.sum(np.linalg.norm(rel_ego, axis=1) <= COUNT_RADIUS_M))
    else:
        agent_xy = np.zeros((0, 2))
        n_50 = 0

    ahead_gap: float | None = None
    ahead_rel: float | None = None
    behind_gap: float | None = None
    left_free = scene.lane_index > 0
    right_free = scene.lane_index < scene.lane_count - 1

    if scene.lanes and n_agents:
        lane = scene.lanes[scene.ego_lane]
        poly = np.asarray(lane.centerline, dtype=float)  # (M, 2) world, metres
        width = lane.width_m
        s_ego, l_ego = project_to_polyline(ego_xy, poly)
        s_ag, l_ag = project_to_polyline(agent_xy, poly)  # (N,), (N,)
        ds = s_ag - float(s_ego)  # along the ego lane, metres
        for i, agent in enumerate(agents):
            half_lengths = (agent.length_m + ego.length_m) / 2.0
            if ds[i] >= 0:
                gap = max(float(ds[i]) - half_lengths, 0.0)
            else:
                gap = -max(float(-ds[i]) - half_lengths, 0.0)
            lat = float(l_ag[i])
            if abs(lat) < width / 2.0:
                if 0 <= gap <= GAP_HORIZON_M and ds[i] > 0:
                    if ahead_gap is None or gap < ahead_gap:
                        heading = _tangent_heading(poly, float(s_ag[i]))
                        v_along = agent.vx_mps * math.cos(heading) + agent.vy_mps * math.sin(
                            heading
                        )
                        ahead_gap, ahead_rel = gap, v_along - ego.speed_mps
                elif ds[i] <= 0 and -gap <= GAP_HORIZON_M:
                    if behind_gap is None or -gap < behind_gap:
                        behind_gap = -gap
            elif -FREE_BEHIND_M <= gap <= FREE_AHEAD_M:
                if -1.5 * width < lat <= -0.5 * width:
                    left_free = False
                elif 0.5 * width <= lat < 1.5 * width:
                    right_free = False
        log.debug("facts: s_ego=%.1f l_ego=%.2f", float(s_ego), float(l_ego))

    return SceneFacts(
        kind=scenario_kind(scene.scenario),
        speed_mps=float(ego.speed_mps),
        lane_index=int(scene.lane_index),
        lane_count=int(scene.lane_count),
        n_vehicles_50m=n_50,
        nearest_ahead_gap_m=None if ahead_gap is None else round(ahead_gap, 2),
        nearest_ahead_rel_speed_mps=None if ahead_rel is None else round(ahead_rel, 2),
        nearest_behind_gap_m=None if behind_gap is None else round(behind_gap, 2),
        left_lane_free=bool(left_free),
        right_lane_free=bool(right_free),
        speed_min_mps=float(scene.speed_min_mps),
        speed_max_mps=float(scene.speed_max_mps),
    )
