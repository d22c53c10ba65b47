"""DATS rule stream: the rule-based trajectory scorer (paper §III-C; docs/design/scorer.md, "The cost").

    C_total = C_safety + C_comfort
    C_safety  = w_coll·C_coll + w_dis·C_dis + w_dev·C_dev + w_speed·C_speed
    C_comfort = w_lat·C_lat + w_lon·C_lon + w_cent·C_cent

Every term is computed for all candidates at once, on waypoints 0.5 s apart with the ego's
current position (the ego-frame origin) prepended as the t = 0 sample.

Scale (docs/design/scorer.md, "Scale: collision-free first"): with raw units a colliding candidate could win on distance alone, so
(1) the non-binary terms are normalised to be O(1), each by the normaliser named below, and
(2) selection is lexicographic like PDM-Closed: collision-free candidates first; only when
every candidate collides does the latest first contact win (ties by C_total). A learned set's
escapes (lane changes, ``fts.ESCAPE_PROFILES``) are outside that choice: a collision-free one
replaces it where MOBIL wants its lane change and the lane goes on (:func:`escapes_wanted`), and
the choice itself stays in the ego's lane (or an escape is under way).

Normalisers:
* C_dis  — metres / (v_max · 1 s): 1.0 means the plan ends one second of travel short of
  (or beside) the target.
* C_dev  — radians / π.
* C_speed — already relative (paper).
* C_lat  — m/s² / A_LAT_MAX_MPS2 (nuPlan's lateral acceleration bound, 4.89 m/s²).
* C_lon  — dimensionless (j / j_max with j_max = 5 m/s³, paper).
* C_cent — m/s² / A_LAT_MAX_MPS2.

C_lat is max|l''·ṡ² + l'·s̈| with l' = dl/ds, l'' = d²l/ds² in the ego lane's Frenet frame.
By the chain rule that expression equals d²l/dt² exactly, which is what we evaluate (it stays
defined when ṡ → 0, where dl/ds does not).

The hard rule C_coll ∈ {0, 1} (contacts, the collision margin, the road edge, reversing, the
turning circle) lives in :mod:`services.planner.collision`, the agents' prediction in
:mod:`services.planner.prediction`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
import numpy as np

from services.common import geometry as geo
from services.common.weights import BASE_WEIGHTS, WEIGHT_NAMES
from services.planner import mobil
from services.planner.context import DT_S, ScoringContext
from services.planner import style_costs
from services.planner.collision import (
    LEAVING_MARGIN,
    MARGIN_TIERS,
    CollisionCheck,
    Margin,
    margin_hits,
    collision_check,
    lane_headings,
)

J_MAX_MPS3 = 5.0
A_LAT_MAX_MPS2 = 4.89
EPS = 1e-6
DIS_NORMALISER_S = 1.0

COST_NAMES: tuple[str, ...] = ("c_coll", "c_dis", "c_dev", "c_speed", "c_lat", "c_lon", "c_cent")
#: Which weight multiplies which cost.
WEIGHT_OF: dict[str, str] = {
    "c_coll": "w_coll",
    "c_dis": "w_dis",
    "c_dev": "w_dev",
    "c_speed": "w_speed",
    "c_lat": "w_lat",
    "c_lon": "w_lon",
    "c_cent": "w_cent",
}


@dataclasses.dataclass
class ScoreResult:
    """Per-candidate breakdown (each (N,)), weighted total, and the winner."""

    costs: dict[str, np.ndarray]
    total: np.ndarray  # C_total (N,)
    first_contact_s: np.ndarray  # (N,) time of first bare contact/off-road/unreachable waypoint, inf if none
    selected: int
    weights: dict[str, float]
    #: Index in ``MARGIN_TIERS`` of the margin the selected candidate keeps where it is an own
    #: candidate taken at a narrower margin than the full one; 0 otherwise.
    margin_tier: int = 0
    #: The selected candidate's target speed under the style in force (m/s, ``style_terms``); 0
    #: without a style.
    target_speed_mps: float = 0.0

    def as_lists(self) -> dict[str, list[float]]:
        out = {name: [float(v) for v in values] for name, values in self.costs.items()}
        out["C_total"] = [float(v) for v in self.total]
        return out


# ----------------------------------------------------------------------------- cost terms
def c_dis(points: np.ndarray, target: np.ndarray, v_max: float = 30.0) -> np.ndarray:
    """‖p_end − p_target‖ / (v_max · 1 s), floored at 10 m. (N,)"""
    scale = max(v_max * DIS_NORMALISER_S, 10.0)
    return np.linalg.norm(points[:, -1, :] - target[None, :], axis=-1) / scale


def c_dev(points: np.ndarray, target: np.ndarray) -> np.ndarray:
    """mean over segments of the angle between the segment and the vector to the target, / π.

    A segment shorter than 1 cm (standing still) points along the ego's heading (+x).
    """
    full = geo.with_origin(points)  # (N, T+1, 2)
    seg = np.diff(full, axis=-2)  # (N, T, 2)
    to_target = target[None, None, :] - full[:, :-1, :]
    seg_norm = np.linalg.norm(seg, axis=-1)
    seg = np.where(seg_norm[..., None] < 1e-2, np.array([1.0, 0.0]), seg)
    seg_norm = np.linalg.norm(seg, axis=-1)
    tgt_norm = np.maximum(np.linalg.norm(to_target, axis=-1), EPS)
    cos = np.einsum("ntk,ntk->nt", seg, to_target) / (seg_norm * tgt_norm)
    return np.arccos(np.clip(cos, -1.0, 1.0)).mean(axis=-1) / np.pi


def mean_speed(points: np.ndarray, dt_s: float = DT_S) -> np.ndarray:
    """v̄: path length over the horizon / horizon duration. (N,)"""
    return geo.speeds(geo.with_origin(points), dt_s).mean(axis=-1)


def c_speed(
    points: np.ndarray, style: str | None, v_min: float, v_max: float, dt_s: float = DT_S
) -> np.ndarray:
    """Style-dependent speed cost (paper): aggressive penalises v̄ < v_min, conservative
    penalises v̄ > v_max, relative to the band edge. No style decided yet → 0. (N,)"""
    v_bar = mean_speed(points, dt_s)
    if style == "aggressive":
        return np.where(v_bar < v_min, (v_min - v_bar) / v_min, 0.0)
    if style == "conservative":
        return np.where(v_bar > v_max, (v_bar - v_max) / v_max, 0.0)
    if style is None:
        return np.zeros(points.shape[0])
    raise ValueError(f"unknown style {style!r} (valid: aggressive, conservative, None)")


def frenet(points: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(s, l) of the plan with the ego's position prepended, (N, T+1) each, on ``reference``."""
    return geo.project_to_polyline(geo.with_origin(points), reference)


def c_lat(points: np.ndarray, reference: np.ndarray, dt_s: float = DT_S,
          frenet_sl: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """max |l''ṡ² + l'·s̈| = max |d²l/dt²| in the reference lane's Frenet frame, / 4.89. (N,)
    ``frenet_sl``: :func:`frenet` of the points, when the caller has it already."""
    _, lateral = frenet_sl if frenet_sl is not None else frenet(points, reference)  # (N, T+1)
    l_dd = geo.finite_diff(lateral[..., None], dt_s, order=2)[..., 0]  # (N, T-1)
    return np.abs(l_dd).max(axis=-1) / A_LAT_MAX_MPS2


def c_lon(points: np.ndarray, dt_s: float = DT_S, j_max: float = J_MAX_MPS3) -> np.ndarray:
    """Σ(j/j_max)² / (Σ|j/j_max| + ε) over the longitudinal jerk of the path. (N,)"""
    v = geo.speeds(geo.with_origin(points), dt_s)  # (N, T)
    jerk = geo.finite_diff(v[..., None], dt_s, order=2)[..., 0] / j_max  # (N, T-2)
    return (jerk**2).sum(-1) / (np.abs(jerk).sum(-1) + EPS)


def c_cent(points: np.ndarray, dt_s: float = DT_S) -> np.ndarray:
    """Σa_c² / (Σ|a_c| + ε) with a_c = v²κ, / 4.89. (N,)"""
    a_c = geo.centripetal_accel(geo.with_origin(points), dt_s)  # (N, T+1)
    return (a_c**2).sum(-1) / (np.abs(a_c).sum(-1) + EPS) / A_LAT_MAX_MPS2


# ----------------------------------------------------------------------------- scorer
#: An escape's lane must go on beside the ego's for 8 s of travel, within [40, 120] m (the sim
#: reports lanes 130 m ahead): a lane that ends sooner (a merge's acceleration lane, 80 m) is no
#: way out, and on a curved road (a roundabout) the ego lane's straight continuation leaves the
#: road, so there are no escapes there. The ego's own lane ending that soon is a reason to leave it.
ESCAPE_LANE_AHEAD_S = 8.0
ESCAPE_LANE_AHEAD_M = (40.0, 120.0)


def lane_goes_on(ctx: ScoringContext, side: int) -> bool:
    """Whether the lane ``side`` lane widths from the ego's (0: its own) lies on the road all along
    the next 8 s of travel (40–120 m), checked every 10 m at its centre."""
    return bool(_lanes_go_on(ctx, np.array([side]))[0])


def _lanes_go_on(ctx: ScoringContext, sides: np.ndarray, s0: float | None = None) -> np.ndarray:
    """:func:`lane_goes_on` for every side in ``sides`` at once (``s0``: the ego's arc length on
    the reference, when the caller has it)."""
    if not ctx.lanes:
        return np.zeros(len(sides), dtype=bool)
    if s0 is None:
        (s0,), _ = geo.project_to_polyline(np.zeros((1, 2)), ctx.reference)
    ahead = float(np.clip(ESCAPE_LANE_AHEAD_S * ctx.ego_speed_mps, *ESCAPE_LANE_AHEAD_M))
    checks = s0 + np.arange(10.0, ahead + 1e-6, 10.0)  # (P,) every 10 m
    s = np.broadcast_to(checks, (len(sides), len(checks)))
    offsets = np.broadcast_to(np.asarray(sides, float)[:, None] * ctx.lane_width_m, s.shape)
    centres = geo.frenet_to_xy(ctx.reference, s, offsets)  # (S, P, 2)
    dist = geo.distance_to_polylines(centres, ctx.lanes) - ctx.lane_half_widths[:, None, None]  # (L, S, P)
    return (dist.min(axis=0) <= 0.0).all(axis=1)


def escapes_wanted(points: np.ndarray, ctx: ScoringContext,
                   frenet_sl: tuple[np.ndarray, np.ndarray] | None = None, escape_side: int = 0,
                   gate: style_costs.MobilParams = style_costs.MOBIL_BY_STYLE[None]) -> np.ndarray:
    """(E,) whether MOBIL wants the lane change of each escape candidate ``points`` (E, T, 2):
    the lane on the side it moves to (``frenet_sl``: :func:`frenet` of the points, when the caller
    has it), which must go on ahead (:func:`lane_goes_on`). ``escape_side``: the side of a lane
    change under way (0: none), which needs MOBIL's safety criterion only; so does every lane
    change when the ego's own lane ends ahead. ``gate``: MOBIL's thresholds (the style's eagerness,
    ``style_costs.MOBIL_BY_STYLE``)."""
    s, lateral = frenet(points, ctx.reference) if frenet_sl is None else frenet_sl
    s_ego = float(s[0, 0])  # the origin comes first
    sides = np.sign(lateral[:, -1] - lateral[:, 0]).astype(int)
    goes_on = _lanes_go_on(ctx, np.append(sides, 0), s_ego)  # the escapes' lanes, then the ego's own
    sides = np.where(goes_on[:-1], sides, 0)
    ends = bool(sides.any()) and not goes_on[-1]  # the ego's lane ends: leave it where safe
    wanted = mobil.lane_changes_wanted(ctx.agents_pos, ctx.agents_vel, ctx.reference, ctx.lane_width_m,
                                       ctx.ego_speed_mps, ctx.speed_max_mps, sides, committed_side=escape_side,
                                       mandatory=ends, s_ego=s_ego, min_gain_mps2=gate.min_gain_mps2,
                                       max_braking_imposed_mps2=gate.max_braking_imposed_mps2)
    return wanted & (sides != 0)


def _select(free: np.ndarray, total: np.ndarray, first: np.ndarray, clear: np.ndarray,
            own: np.ndarray, allowed: np.ndarray) -> int:
    """Lexicographic choice among ``allowed``: the cheapest free ``own`` one, else the cheapest free
    one, else the latest bare contact, then the most violation-free waypoints, then the cheapest."""
    if (free & own & allowed).any():
        return int(np.argmin(np.where(free & own & allowed, total, np.inf)))
    if (free & allowed).any():
        return int(np.argmin(np.where(free & allowed, total, np.inf)))
    latest = allowed & (first == first[allowed].max())
    most_clear = latest & (clear == clear[latest].max())
    return int(np.argmin(np.where(most_clear, total, np.inf)))


def _checked_weights(weights: Mapping[str, float] | None) -> dict[str, float]:
    """``weights`` (base weights for None) as a dict; ValueError naming any missing weight."""
    w = dict(BASE_WEIGHTS if weights is None else weights)
    missing = set(WEIGHT_NAMES) - set(w)
    if missing:
        raise ValueError(f"weights missing {sorted(missing)}")
    return w


def _check_layout(points: np.ndarray, fallback_count: int, escape_count: int, variant_count: int) -> None:
    """ValueError unless ``points`` is (N >= 1, T, 2) and the counts leave at least one own
    candidate that is no pace variant (``candidates.candidate_kind`` tells the parts apart)."""
    if points.ndim != 3 or points.shape[-1] != 2 or points.shape[0] == 0:
        raise ValueError(f"candidates must have shape (N >= 1, T, 2), got {points.shape}")
    n = len(points)
    if not 0 <= fallback_count < n:
        raise ValueError(f"fallback_count must be in [0, {n}), got {fallback_count}")
    if not 0 <= escape_count < n - fallback_count:
        raise ValueError(f"escape_count must be in [0, {n - fallback_count}), got {escape_count}")
    if not 0 <= variant_count < n - fallback_count - escape_count:
        raise ValueError(f"variant_count must be in [0, {n - fallback_count - escape_count}), got {variant_count}")


def _escapes_in_play(points: np.ndarray, ctx: ScoringContext, sl: tuple[np.ndarray, np.ndarray],
                     style: str | None, escape: np.ndarray, escape_side: int, free: np.ndarray,
                     own: np.ndarray, selected: int) -> np.ndarray:
    """(N,) bool: the collision-free escapes whose lane change the style's MOBIL gate wants, to
    compete on C_total for the choice. A gate that decides by cost, with no escape under way and
    none wanted for its gain, lets every safe escape compete with the choice itself (kept among
    them when it is a free own candidate)."""
    gate = style_costs.MOBIL_BY_STYLE.get(style, style_costs.MOBIL_BY_STYLE[None])
    esc_sl = (sl[0][escape], sl[1][escape])
    wanted = escape & free
    wanted[escape] &= escapes_wanted(points[escape], ctx, esc_sl, escape_side, gate)
    if gate.by_cost and not escape_side and not wanted.any():
        wanted = escape & free
        wanted[escape] &= escapes_wanted(points[escape], ctx, esc_sl, 0, gate._replace(min_gain_mps2=-np.inf))
        wanted[selected] = bool(wanted.any()) and bool(free[selected] and own[selected])
    return wanted


def score(
    points: np.ndarray,
    ctx: ScoringContext,
    weights: Mapping[str, float] | None = None,
    style: str | None = None,
    dt_s: float = DT_S,
    fallback_count: int = 0,
    escape_count: int = 0,
    escape_side: int = 0,
    variant_count: int = 0,
) -> ScoreResult:
    """Score candidates ``points`` (N, T, 2) (ego frame, metres, ``dt_s`` apart).

    The candidates are the proposer's own, then ``escape_count`` escapes, then ``fallback_count``
    fallbacks (braking members appended to a learned set). Selection is lexicographic over the own
    and fallback candidates: the cheapest collision-free own one, else the cheapest own one free at
    the widest narrower margin (``MARGIN_TIERS``; the result's ``margin_tier``), else the cheapest
    collision-free fallback, else the tie-break over all of them (latest bare contact, then most
    violation-free waypoints, then the cheapest). An escape is collision-free at ``LEAVING_MARGIN``
    (no time gap towards the cars of the lane it leaves).
    A collision-free escape whose lane change MOBIL wants
    (:func:`escapes_wanted`; ``escape_side``: the side of one under way) then replaces that choice
    (the cheapest such escape), unless the choice already ends in another lane and no escape is
    under way: the escapes are there for a learned set that stays behind a blocked lane, and where
    a learned plan changes lanes itself it follows the expert's timing better than the fixed escape
    profile. An escape once begun is finished as an escape: handed to a slower learned lane change
    half-way, the free lane can be lost (docs/design/scorer.md, "Escapes").

    ``variant_count``: how many of the own candidates, the last ones, are a style's pace variants
    (``core.with_pace_variants``). A style chooses among the own candidates that keep the full
    margin. Where none does, it has no say: the narrower margins, the fallbacks and the tie-break
    choose among the proposer's own candidates and the fallbacks at base weights and base terms,
    exactly as without a style: priced with the style's terms there, a pace variant that brakes less
    than its learned plan can win on cost and hit the car it was braking for (docs/design/scorer.md,
    "Braking fallbacks").
    """
    points = np.asarray(points, dtype=float)
    _check_layout(points, fallback_count, escape_count, variant_count)
    w = _checked_weights(weights)
    n = len(points)
    sl = frenet(points, ctx.reference)  # shared by the margin boxes and C_lat
    check = collision_check(points, ctx, dt_s, sl)
    coll = check.c_coll
    index = np.arange(n)
    own = index < n - fallback_count - escape_count
    escape = ~own & (index < n - fallback_count)
    if escape_count and ctx.agents_future.shape[0] and (coll[escape] > 0).any():
        coll[escape] = np.where(_free_at(points, ctx, dt_s, sl, check, escape, LEAVING_MARGIN), 0.0, coll[escape])
    first = check.first_contact_s(dt_s)
    costs = {
        "c_coll": coll,
        "c_dis": c_dis(points, ctx.target, ctx.speed_max_mps),
        "c_dev": c_dev(points, ctx.target),
        "c_speed": c_speed(points, style, ctx.speed_min_mps, ctx.speed_max_mps, dt_s),
        "c_lat": c_lat(points, ctx.reference, dt_s, sl),
        "c_lon": c_lon(points, dt_s),
        "c_cent": c_cent(points, dt_s),
    }
    v_target = np.zeros(n)
    base_costs = costs if style is None else dict(costs)  # the base terms, kept for the hard rule's choice
    if style is not None:
        styled, v_target = style_terms(points, ctx, style, coll, dt_s, check.poses)
        costs.update(styled)
    total = sum(w[WEIGHT_OF[name]] * value for name, value in costs.items())
    free = coll == 0
    clear = check.clear_waypoints()
    if (free & own).any():
        selected, tier = _select(free, total, first, clear, own, ~escape), 0
    else:  # no own candidate keeps the full margin: the base DATS's choice, the style has no say
        proposed = own & (index < n - fallback_count - escape_count - variant_count)
        base_total = sum(BASE_WEIGHTS[WEIGHT_OF[name]] * value for name, value in base_costs.items())
        selected = _select(free, base_total, first, clear, proposed, ~escape & (proposed | ~own))
        selected, tier = _narrower_margin(points, ctx, dt_s, sl, check, proposed, base_total, selected)
    if escape_count and (escape & free).any() and (escape_side or not _changes_lane(sl[1][selected], ctx)):
        wanted = _escapes_in_play(points, ctx, sl, style, escape, escape_side, free, own, selected)
        if wanted.any():
            chosen = int(np.argmin(np.where(wanted, total, np.inf)))
            selected, tier = chosen, (tier if chosen == selected else 0)
    return ScoreResult(costs=costs, total=total, first_contact_s=first, selected=selected, weights=w,
                       margin_tier=tier, target_speed_mps=float(v_target[selected]))


def style_terms(points: np.ndarray, ctx: ScoringContext, style: str, hard: np.ndarray,
                dt_s: float, poses: tuple[np.ndarray, np.ndarray, np.ndarray]
                ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The terms a style in force replaces (``style_costs``), and each candidate's target speed
    (m/s, (N,)): C_speed and C_dis against the style's target (aggressive: C_speed against what
    each candidate's path allows of it, ``style_costs.approach_speed``), C_lon from the measured
    state, and C_coll = the hard rule ``hard`` (N,) ∈ {0, 1} or, for a collision-free candidate,
    ``RISK_SHARE`` × its graded risk. ``poses``: the ego's poses along the candidates
    (``CollisionCheck.poses``)."""
    if style not in ("aggressive", "conservative"):
        raise ValueError(f"unknown style {style!r} (valid: aggressive, conservative, None)")
    lead = style_costs.leader_speed(ctx.agents_pos, ctx.agents_vel)
    v_style = style_costs.target_speed(style, ctx.speed_min_mps, ctx.speed_max_mps, lead)
    horizon_s = dt_s * points.shape[1]
    _, unit, speed = poses
    time_gap_s = style_costs.RISK_TIME_GAP_S[style]
    leader = style_costs.path_leader(points, unit, ctx.agents_future, ctx.agents_length, ctx.ego_length_m, dt_s)
    risk = style_costs.c_risk(points, unit, speed, ctx.agents_future, ctx.agents_length, ctx.ego_length_m,
                              time_gap_s, dt_s, leader)
    v_path = None
    if style == "aggressive":
        v_path = np.clip(style_costs.approach_speed(leader, time_gap_s), style_costs.MIN_TARGET_SPEED_MPS, v_style)
    return {
        "c_coll": np.where(hard > 0, hard, style_costs.RISK_SHARE * risk),
        "c_dis": style_costs.c_dis_style(points, ctx.target, v_style, ctx.speed_max_mps, horizon_s),
        "c_speed": style_costs.c_speed_style(points, v_style, dt_s, v_path),
        "c_lon": style_costs.c_lon_style(points, ctx.ego_speed_mps, ctx.ego_accel_mps2, dt_s),
    }, np.full(len(points), v_style) if v_path is None else v_path


def _changes_lane(lateral: np.ndarray, ctx: ScoringContext) -> bool:
    """Whether a plan with Frenet offsets ``lateral`` (T+1,) on the ego lane ends in another lane
    (more than half a lane width off the ego lane's centre)."""
    return bool(abs(lateral[-1]) > 0.5 * ctx.lane_width_m)


def _free_at(points: np.ndarray, ctx: ScoringContext, dt_s: float, sl: tuple[np.ndarray, np.ndarray],
             check: CollisionCheck, rows: np.ndarray, margin: Margin) -> np.ndarray:
    """(R,) whether each candidate of ``rows`` (a mask) is free at ``margin`` towards the agents.
    Only the agent margin is checked again: every other violation in ``check`` (bare contact,
    off-road, edge, reversing, turning circle) stands."""
    pts = points[rows]
    poses = tuple(p[rows] for p in check.poses)
    lane_heading = lane_headings(pts, ctx.reference, sl[0][rows][:, 1:]) if ctx.lanes else None
    other = (check.contact | check.offroad | check.edge_hit | check.reverse | check.tight_turn)[rows]  # (R, T)
    return ~(margin_hits(pts, ctx, poses, lane_heading, margin, dt_s).any(axis=1) | other).any(axis=1)


def _narrower_margin(points: np.ndarray, ctx: ScoringContext, dt_s: float, sl: tuple[np.ndarray, np.ndarray],
                     check: CollisionCheck, own: np.ndarray, total: np.ndarray, selected: int) -> tuple[int, int]:
    """(candidate, tier): the cheapest ``own`` candidate free at the widest of the narrower
    ``MARGIN_TIERS`` (:func:`_free_at`), else (``selected``, 0)."""
    if not ctx.agents_future.shape[0]:
        return selected, 0  # no agents: every margin gives the same verdict
    index = np.flatnonzero(own)
    for tier, margin in enumerate(MARGIN_TIERS[1:], start=1):
        free = _free_at(points, ctx, dt_s, sl, check, own, margin)
        if free.any():
            return int(index[np.argmin(np.where(free, total[own], np.inf))]), tier
    return selected, 0
