"""Back-off: reversing slowly away from a car that reverses into the stopped ego.

highway-env's IDM vehicles reverse when their gap to the car ahead falls below the one they want
(their speed has no floor at zero). In a jam the queue ahead then rolls back at up to ~1.5 m/s,
car after car, and the expert, an IDM vehicle too, rolls back with it. The planner's candidates
never reverse (the scorer rules out plans that turn back on themselves, and the tracker never
brakes the car below standstill), so the ego stood still and was hit (docs/design/scorer.md,
"Back-off").

:func:`back_off_plan` is a reflex next to the scorer's choice (``PlanningCycle``). The ego must be
slow (``STOPPED_MPS``) and the car ahead in its lane must come backwards, closer than
``TRIGGER_GAP_M`` bumper to bumper. The ego then backs straight off at that car's speed (faster
when the gap is already short), up to ``MAX_SPEED_MPS``, or at a share of it (``SPEED_SHARES``):
the fastest at which every agent behind in the ego's path, predicted to follow the ego by IDM as
highway-env's vehicles do (but never to roll back faster than it already does), stays
``REAR_GAP_M`` behind the ego's rear bumper over the next ``REAR_CHECK_S``. Where none is, it
stands still as before.
"""

from __future__ import annotations

import numpy as np

from services.common import geometry as geo
from services.common.contract.scene import SceneState
from services.planner import mobil

#: The reflex engages at or below this ego speed (m/s; it is negative while backing off). Not only
#: at standstill: an ego still creeping towards a car that rolls back closes the gap from its side
#: too, and a lower threshold engaged too late; from here the back-off plan stops the car in under
#: a second and rolls it back (docs/design/scorer.md, "Back-off").
STOPPED_MPS = 2.0
#: The car ahead counts as reversing when it comes towards the ego faster than this (m/s).
REVERSING_MPS = 0.2
#: Back off only when the reversing car is closer than this, bumper to bumper (m): IDM's jam gap.
TRIGGER_GAP_M = 5.0
#: Below this gap (m) the ego backs off faster than the car comes, by ``CLOSE_GAIN_PER_S`` per metre short.
CLOSE_GAP_M = 2.5
CLOSE_GAIN_PER_S = 0.5
MAX_SPEED_MPS = 2.0
#: Every agent behind must stay this far from the ego's rear bumper (m) over the next
#: ``REAR_CHECK_S`` (the reflex is decided again every 0.1 s cycle; the gap is the room left to
#: stop in: from 2 m/s the tracker stops the car within 1.1 s and 1.0 m).
REAR_GAP_M = 2.0
REAR_CHECK_S = 1.0
#: Where the road behind does not allow the wanted back-off speed, these shares of it are tried in
#: turn: backing off slower still delays the contact, and the car ahead stops rolling back once its
#: own gap is restored.
SPEED_SHARES = (1.0, 0.75, 0.5, 0.25)
#: The followers' IDM braking limit (highway-env's ``ACC_MAX``) and prediction step.
FOLLOWER_BRAKE_MPS2 = 6.0
SUBSTEP_S = 0.1
#: An agent is in the ego's path when its centre is within this much of half both widths sideways (m).
PATH_LATERAL_MARGIN_M = 0.3


def back_off_plan(scene: SceneState, horizon: int = 6, dt_s: float = 0.5) -> np.ndarray | None:
    """A straight backwards plan (horizon, 2), ego frame, when the ego should back off (module
    docstring); None otherwise."""
    ego = scene.ego
    if ego.speed_mps > STOPPED_MPS or not scene.agents:
        return None
    origin = np.array([ego.x_m, ego.y_m])
    pos = geo.world_to_ego(np.array([[a.x_m, a.y_m] for a in scene.agents]), origin, ego.heading_rad)
    vel = np.array([[a.vx_mps, a.vy_mps] for a in scene.agents]) @ geo.rotation(ego.heading_rad)
    length = np.array([a.length_m for a in scene.agents])
    width = np.array([a.width_m for a in scene.agents])
    in_path = np.abs(pos[:, 1]) <= (ego.width_m + width) / 2 + PATH_LATERAL_MARGIN_M
    bumper_gap = np.abs(pos[:, 0]) - (ego.length_m + length) / 2  # (A,) along the ego's heading
    ahead = in_path & (pos[:, 0] > 0)
    if not ahead.any():
        return None
    lead = int(np.argmin(np.where(ahead, pos[:, 0], np.inf)))
    coming = -vel[lead, 0]
    if coming <= REVERSING_MPS or bumper_gap[lead] >= TRIGGER_GAP_M:
        return None
    wanted = min(coming + CLOSE_GAIN_PER_S * max(0.0, CLOSE_GAP_M - bumper_gap[lead]), MAX_SPEED_MPS)
    behind = in_path & (pos[:, 0] < 0)
    for speed in wanted * np.array(SPEED_SHARES):  # the fastest the road behind allows
        if not behind.any() or _rear_stays_free(pos[behind, 0], vel[behind, 0], length[behind], ego.length_m,
                                                speed, REAR_CHECK_S, scene.speed_max_mps):
            t = dt_s * np.arange(1, horizon + 1)
            return np.stack([-speed * t, np.zeros_like(t)], axis=-1)
    return None


def _rear_stays_free(x: np.ndarray, v: np.ndarray, length: np.ndarray, ego_length_m: float,
                     back_speed: float, horizon_s: float, desired_speed: float) -> bool:
    """Whether the agents behind (centres ``x`` < 0 and speeds ``v`` along the ego's heading,
    lengths ``length``) stay ``REAR_GAP_M`` behind the ego's rear bumper while the ego backs off
    at ``back_speed`` for ``horizon_s``: each one follows the ego by IDM, as highway-env's vehicles
    do (braking at most ``FOLLOWER_BRAKE_MPS2``). It is not counted on to make room: one standing
    or driving forwards brakes to a standstill at most, one rolling back keeps its speed at most."""
    x, v = np.asarray(x, float).copy(), np.asarray(v, float).copy()
    floor = np.minimum(v, 0.0)
    for k in range(1, round(horizon_s / SUBSTEP_S) + 1):
        ego_x = -back_speed * k * SUBSTEP_S
        a = mobil.idm_accel(v, desired_speed, ego_x - x, -back_speed)
        v = np.maximum(v + np.clip(a, -FOLLOWER_BRAKE_MPS2, mobil.A_MAX_MPS2) * SUBSTEP_S, floor)
        x += v * SUBSTEP_S
        if ((ego_x - ego_length_m / 2) - (x + length / 2) < REAR_GAP_M).any():
            return False
    return True
