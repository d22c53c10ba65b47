"""MOBIL lane-change gate for the escape candidates (DATS, ``scorer.score``).

The diffusion planner imitates an expert (highway-env's IDM/MOBIL) that changes lanes early,
before a slow or stopped car ahead forces it to brake. The learned candidates seldom leave the
lane; behind a blocked lane they brake to a stop and stay there with a free lane beside the ego
(docs/design/scorer.md, "Escapes"). The proposer therefore appends one lane change to each side
(``fts.ESCAPE_PROFILES``), and the scorer takes one only where this gate says the lane is worth
it and the candidate is collision-free.

The gate is MOBIL (Kesting, Treiber & Helbing, 2007) with politeness 0, on the intelligent
driver model (IDM), both as highway-env's own vehicles use them:

* incentive: the ego's IDM acceleration behind the target lane's leader exceeds the one behind
  its own leader by more than ``MIN_GAIN_MPS2``, and the target lane's *outlook* (the lowest
  speed among its cars up to the look-ahead) is no worse than the ego lane's. IDM sees the nearest
  car only: right behind its own leader the ego gains by moving beside it even where the lane
  beside slows to a pile-up further on, and such an escape can stand the ego still for the rest
  of the episode (docs/design/scorer.md, "Escapes");
* safety: neither the ego behind its new leader nor the new follower behind the ego has to
  brake harder than ``MAX_BRAKING_IMPOSED_MPS2``;
* hysteresis: a lane change under way (the proposer's ``escape_side``) needs the safety
  criterion only, so that it is finished once begun instead of abandoned half-way when the
  incentive dips below the threshold; so does any lane change out of a lane that ends
  (``mandatory``, decided by the scorer from the lane geometry).

Everything is measured in the ego lane's Frenet frame of the scoring context: an agent belongs
to the lane whose centre its lateral offset is nearest, and gaps are centre-to-centre distances
along the lane (IDM's jam distance ``S0_M`` includes a car length, as in highway-env).
"""

from __future__ import annotations

import numpy as np

from services.common import geometry as geo

#: IDM parameters (highway-env's ``IDMVehicle`` defaults).
A_MAX_MPS2 = 3.0  # comfortable acceleration
B_COMFORT_MPS2 = 5.0  # comfortable deceleration
S0_M = 10.0  # jam distance between centres (5 m gap + a 5 m car)
TIME_GAP_S = 1.5
DELTA = 4.0
#: MOBIL: the ego's acceleration gain a lane change must bring. highway-env's vehicles use
#: 0.2 m/s²; a learned plan in charge is worth more than a marginal gain, so a whole 1 m/s².
MIN_GAIN_MPS2 = 1.0
#: MOBIL safety criterion: the braking a lane change may impose on the ego or its new follower.
MAX_BRAKING_IMPOSED_MPS2 = 2.0
#: Outlook: a lane's lowest speed among its cars up to this far ahead. A lane change is wanted only
#: into a lane whose outlook is no worse than the ego lane's by more than the tolerance.
OUTLOOK_M = 120.0
OUTLOOK_TOLERANCE_MPS = 1.0


def idm_accel(speed: np.ndarray | float, desired_speed: float, gap_m: np.ndarray | float,
              lead_speed: np.ndarray | float) -> np.ndarray:
    """IDM acceleration (m/s²) at ``speed`` behind a leader ``gap_m`` ahead (centre to centre)
    driving at ``lead_speed``; ``gap_m = inf`` for a free road."""
    v = np.asarray(speed, dtype=float)
    free = A_MAX_MPS2 * (1.0 - (np.maximum(v, 0.0) / max(desired_speed, 1e-3)) ** DELTA)
    dv = v - np.asarray(lead_speed, dtype=float)
    wanted = S0_M + np.maximum(0.0, v * TIME_GAP_S + v * dv / (2.0 * np.sqrt(A_MAX_MPS2 * B_COMFORT_MPS2)))
    gap = np.maximum(np.asarray(gap_m, dtype=float), 0.1)
    return free - A_MAX_MPS2 * (wanted / gap) ** 2


def _along_lanes(agents_pos: np.ndarray, agents_vel: np.ndarray, reference: np.ndarray, lane_width_m: float,
                 s_ego: float | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s, lane, speed) (A,) of each agent: arc length ahead of the ego on ``reference``, lane
    (0: the ego's, -1 / +1 beside it, by the nearest lane centre) and speed along the lane."""
    if not len(agents_pos):
        s = lateral = speed = np.zeros(0)
    else:
        s, lateral, tangent = geo.project_to_polyline_with_tangent(np.asarray(agents_pos, float), reference)
        speed = np.einsum("ak,ak->a", np.asarray(agents_vel, float), tangent)
    if s_ego is None:
        (s_ego,), _ = geo.project_to_polyline(np.zeros((1, 2)), reference)
    lane = np.rint(lateral / lane_width_m).astype(int) if len(lateral) else np.zeros(0, int)
    return s - s_ego, lane, speed


def _leader(s: np.ndarray, speed: np.ndarray, in_lane: np.ndarray) -> tuple[float, float]:
    """(gap, speed) of the nearest car ahead among ``in_lane``; (inf, 0) for a free lane."""
    ahead = in_lane & (s > 0.0)
    if not ahead.any():
        return np.inf, 0.0
    i = int(np.argmin(np.where(ahead, s, np.inf)))
    return float(s[i]), float(speed[i])


def own_lane_accel(agents_pos: np.ndarray, agents_vel: np.ndarray, reference: np.ndarray, lane_width_m: float,
                   ego_speed_mps: float, desired_speed_mps: float, s_ego: float | None = None) -> float:
    """The ego's IDM acceleration (m/s²) behind the leader of its own lane (arguments as for
    :func:`lane_changes_wanted`)."""
    s, lane, speed = _along_lanes(agents_pos, agents_vel, reference, lane_width_m, s_ego)
    gap, lead_v = _leader(s, speed, lane == 0)
    return float(idm_accel(ego_speed_mps, desired_speed_mps, gap, lead_v))


def lane_changes_wanted(agents_pos: np.ndarray, agents_vel: np.ndarray, reference: np.ndarray,
                        lane_width_m: float, ego_speed_mps: float, desired_speed_mps: float,
                        sides: np.ndarray, committed_side: int = 0, mandatory: bool = False,
                        s_ego: float | None = None, min_gain_mps2: float = MIN_GAIN_MPS2,
                        max_braking_imposed_mps2: float = MAX_BRAKING_IMPOSED_MPS2) -> np.ndarray:
    """For each side in ``sides`` (-1: the lane at −1 lane widths, +1: at +1), whether MOBIL
    wants the ego (at the origin, heading +x, ``ego_speed_mps``) to change into it. Agents
    ``agents_pos``, ``agents_vel`` (A, 2) ego frame; ``reference`` the ego lane's centreline.
    ``committed_side``: a lane change under way to that side needs the safety criterion only
    (hysteresis: it is finished once begun, unless it became unsafe); ``mandatory``: so does
    every lane change (the ego's lane ends). ``s_ego``: the ego's arc length on ``reference``,
    when the caller has it. ``min_gain_mps2``, ``max_braking_imposed_mps2``: MOBIL's thresholds (a
    style's eagerness)."""
    sides = np.asarray(sides, dtype=int)
    s, lane, speed = _along_lanes(agents_pos, agents_vel, reference, lane_width_m, s_ego)

    def outlook(in_lane: np.ndarray) -> float:
        """The lowest speed among the lane's cars up to ``OUTLOOK_M`` ahead (inf: none)."""
        ahead = in_lane & (s > 0.0) & (s <= OUTLOOK_M)
        return float(speed[ahead].min()) if ahead.any() else np.inf

    gap, lead_v = _leader(s, speed, lane == 0)
    a_now = idm_accel(ego_speed_mps, desired_speed_mps, gap, lead_v)
    own_outlook = outlook(lane == 0)
    out = np.zeros(len(sides), dtype=bool)
    for k, side in enumerate(sides):
        in_lane = lane == side
        gap, lead_v = _leader(s, speed, in_lane)
        a_new = idm_accel(ego_speed_mps, desired_speed_mps, gap, lead_v)
        behind = in_lane & (s <= 0.0)
        a_follower = np.inf
        if behind.any():
            j = int(np.argmax(np.where(behind, s, -np.inf)))
            a_follower = idm_accel(speed[j], desired_speed_mps, -s[j], ego_speed_mps)
        safe = min(a_new, a_follower) >= -max_braking_imposed_mps2
        gain = a_new - a_now > min_gain_mps2 and outlook(in_lane) >= own_outlook - OUTLOOK_TOLERANCE_MPS
        incentive = gain or (side != 0 and (mandatory or side == committed_side))
        out[k] = bool(safe and incentive)
    return out
