"""Agent prediction for the scorer: where each agent is at the waypoint times (ego frame).

Constant velocity along the agent's own lane, with a lane change ending in the next lane
(:func:`predict_agents`).
"""

from __future__ import annotations

import numpy as np

from services.common import geometry as geo


#: Lanes whose direction differs from an agent's own lane by more than this (cos) are not
#: where its lane change can end.
PARALLEL_LANE_COS = 0.9
#: Below this lateral speed (m/s) an agent is keeping its lane.
LANE_KEEP_LAT_MPS = 0.3


def predict_agents(pos: np.ndarray, vel: np.ndarray, lanes: list[np.ndarray], times: np.ndarray,
                   turning: np.ndarray | None = None) -> np.ndarray:
    """Agent centres (A, T, 2) at ``times`` (T,): constant velocity along the agent's lane, with a
    lane change ending in the next lane (ego frame throughout; ``pos``, ``vel`` (A, 2); ``lanes``
    centrelines).

    * Its lane is the nearest one that runs its way (:func:`_own_lanes`). The nearest centreline
      alone can be a crossing lane at a junction (at the roundabout, the entry a ring car is
      passing), along which a car at full speed was predicted standing still, next to the ego's
      path for all 3 s; on the test split that was 1 of the 5 roundabout samples where the scorer
      refused every learned plan and braked (docs/design/scorer.md, "Agent prediction").
    * It moves along the direction of that lane at its position at its speed along it. (Following
      the lane's curve instead predicts the roundabout's ring cars better, but the expert enters
      the ring in front of them, counting on them to brake; with the curve the scorer refused the
      learned plans at 9 of the 40 roundabout samples instead of 4: same page.)
    * Plain constant velocity carries a lane changer's lateral speed on for the whole 3 s, across
      two or three lanes (highway-env's vehicles change lanes at up to 0.5 rad, 4 m/s sideways);
      the scorer then saw it in lanes it never reaches and flagged the expert's own
      (collision-free) future as a bare contact in 5 % of the held-out samples. So it moves
      sideways at its lateral speed only until it reaches the centreline of the next parallel
      lane in that direction (its own, if it is heading back to it); with no such lane it keeps
      its lateral place.
    * An agent that turns in place (``turning`` (A,) bool: rolling back and turning, see the
      context's ``TURNING_MIN_RADPS``) keeps its lateral place too. Its reported velocity runs
      along its heading, and a car reversing with its wheels turned does not go that way
      (docs/design/scorer.md, "Agent prediction"). Its box turns instead
      (``ScoringContext.agents_headings``).

    Without lanes it is plain constant velocity.
    """
    pos = np.asarray(pos, dtype=float)
    vel = np.asarray(vel, dtype=float)
    times = np.asarray(times, dtype=float)
    if not lanes or not len(pos):
        return pos[:, None, :] + vel[:, None, :] * times[None, :, None]
    _, lateral, tangents = geo.project_to_polylines_with_tangent(pos, lanes)  # (L, A), (L, A, 2)
    own = _own_lanes(pos, tangents, vel, lanes)  # (A,)
    cols = np.arange(len(pos))
    u = tangents[own, cols]  # (A, 2) own lane's direction at the agent
    n = np.stack([-u[:, 1], u[:, 0]], axis=1)  # its +90° side
    v_lon = np.einsum("ak,ak->a", vel, u)
    v_lat = np.einsum("ak,ak->a", vel, n)
    # where each parallel lane's centreline lies, sideways from the agent (along n)
    parallel = np.einsum("lak,ak->la", tangents, u) > PARALLEL_LANE_COS
    offsets = np.where(parallel, -lateral, np.nan)  # (L, A)
    ahead = offsets * np.sign(v_lat)[None, :]  # > 0: in the direction it is moving
    reach = np.where(ahead > 0.1, ahead, np.inf).min(axis=0)  # (A,)
    reach = np.where(np.isfinite(reach), reach, 0.0)
    reach = np.where(np.abs(v_lat) < LANE_KEEP_LAT_MPS, np.inf, reach)  # lane keeping: as measured
    if turning is not None:
        reach = np.where(turning, 0.0, reach)
    side = np.sign(v_lat)[:, None] * np.minimum(np.abs(v_lat)[:, None] * times[None, :], reach[:, None])
    return pos[:, None, :] + (v_lon[:, None, None] * times[None, :, None]) * u[:, None, :] \
        + side[..., None] * n[:, None, :]


#: An agent's lane: within this of the agent (m, past the lane's ends counted too) ...
OWN_LANE_RADIUS_M = 3.0
#: ... the lane running the agent's way the most (cos of the angle, ties within this go to the
#: nearest), when the agent moves faster than this (m/s); a slower one takes the nearest lane.
OWN_LANE_COS_TIE = 0.02
OWN_LANE_MIN_SPEED_MPS = 1.0


def _own_lanes(pos: np.ndarray, tangents: np.ndarray, vel: np.ndarray, lanes: list[np.ndarray]) -> np.ndarray:
    """(A,) index of each agent's lane (:func:`predict_agents`); ``tangents`` (L, A, 2): each lane's
    direction at each agent."""
    dist = geo.distance_to_polylines(pos, lanes)  # (L, A) to the lane itself, not to its extension
    speed = np.linalg.norm(vel, axis=1)
    moving = speed > OWN_LANE_MIN_SPEED_MPS
    align = np.einsum("lak,ak->la", tangents, vel) / np.maximum(speed, 1e-9)[None, :]
    near = dist <= OWN_LANE_RADIUS_M
    best = np.where(near, align, -np.inf).max(axis=0)  # (A,)
    choosable = near & (align >= best[None, :] - OWN_LANE_COS_TIE)
    by_heading = np.where(choosable, dist, np.inf).argmin(axis=0)
    use = moving & near.any(axis=0) & (best > 0.0)
    return np.where(use, by_heading, dist.argmin(axis=0))
