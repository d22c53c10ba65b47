"""The few-shot labelling rule: the answer a careful driver gives for a set of scene facts.

Used to label the few-shot examples (``comdrive fewshot build``) and, live, by the ``oracle://``
backend (the answer a perfect VLM would give under this rule).

Labelling rule (:func:`label`, written out in ``fewshot_dataset/README.md``)
-----------------------------------------------------------------------------
risk = min(1, max(crowding, headway, closing) + boxed_in + kind_bonus) with

* time_gap = gap / max(speed, 5 m/s) (a queue at walking pace counts its metres, not its seconds)
* headway  = clip((2.0 s - time_gap) / 1.5 s, 0, 1); no leader -> 0
* closing  = clip((10 s - gap / closing_speed) / 6 s, 0, 1) when the leader closes in
  (relative speed < -0.5 m/s), else 0
* crowding = clip((n_vehicles_50m - 2) / 6, 0, 1) * near: the cars around count as much as the
  leader is near, near = 1 while closing in under 10 s to collision, else
  clip((3.0 s - time_gap) / 1.5 s, 0, 1); no leader -> 0. A crowd on the lanes beside, with the
  own lane open 3 s and more ahead, is traffic to drive in, not a risk to drive for.
* boxed_in = 0.2 when neither neighbour lane is free, else 0
* kind_bonus = 0.5 roundabout (always conservative), 0.3 merge, 0 highway

risk >= 0.5 -> conservative with severity c = (risk - 0.5) / 0.5; else aggressive with
freedom f = (0.5 - risk) / 0.5. Adjustments (factors rounded to 2 decimals):

=================  =================================================================
conservative       w_coll I 1.5 + 1.5 c; w_lon I 1.5 + 1.0 c; w_dis III 0.9 - 0.5 c;
                   w_lat II 1.2 + 0.2 c if boxed in; w_cent I 1.5 + 1.0 c in a roundabout
aggressive         w_speed I 1.5 + 1.5 f; w_dis II 1.0 + 0.4 f;
                   w_lat III 0.9 - 0.4 f if there is a leader and a neighbour lane is free
=================  =================================================================
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from services.common import weights
from services.style.facts import GAP_HORIZON_M, SceneFacts

#: Version of :func:`label`; bump it when the rule changes (recorded in the README).
LABEL_RULE_VERSION = 2


def clip01(value: float) -> float:
    return min(max(value, 0.0), 1.0)


def level_factor(level: str, value: float) -> float:
    """``value`` rounded to 2 decimals and clamped into the level's range."""
    low, high = weights.LEVEL_RANGES[level]
    return round(min(max(value, low), high), 2)


@dataclasses.dataclass(frozen=True)
class Risk:
    """The terms of the labelling rule for one fact set (all dimensionless in [0, 1])."""

    crowding: float
    headway: float
    closing: float
    boxed_in: float
    kind_bonus: float
    time_gap_s: float | None  # gap / max(speed, TIME_GAP_MIN_SPEED_MPS)
    ttc_s: float | None  # gap / closing speed, only while closing in

    @property
    def risk(self) -> float:
        return min(1.0, max(self.crowding, self.headway, self.closing) + self.boxed_in
                   + self.kind_bonus)


#: Risk added per scenario kind: merges and roundabouts bring conflicts the facts do not show.
KIND_BONUS: dict[str, float] = {"highway": 0.0, "merge": 0.3, "roundabout": 0.5}
CONSERVATIVE_AT = 0.5
#: The time gap is taken at no less than this speed: 2 m behind a car at a standstill is close.
TIME_GAP_MIN_SPEED_MPS = 5.0
#: Time gaps at which the crowd around stops and starts counting in full (see ``risk_terms``).
CROWD_NEAR_S = (3.0, 1.5)


def risk_terms(facts: SceneFacts) -> Risk:
    """The labelling rule's risk terms (see module docstring)."""
    gap = facts.nearest_ahead_gap_m
    rel = facts.nearest_ahead_rel_speed_mps
    time_gap = ttc = None
    headway = closing = near = 0.0
    if gap is not None:
        time_gap = gap / max(facts.speed_mps, TIME_GAP_MIN_SPEED_MPS)
        headway = clip01((2.0 - time_gap) / 1.5)
        far_s, full_s = CROWD_NEAR_S
        near = clip01((far_s - time_gap) / (far_s - full_s))
        if rel is not None and rel < -0.5:
            ttc = gap / -rel
            closing = clip01((10.0 - ttc) / 6.0)
            if ttc < 10.0:
                near = 1.0
    return Risk(
        crowding=clip01((facts.n_vehicles_50m - 2) / 6.0) * near,
        headway=headway,
        closing=closing,
        boxed_in=0.0 if facts.left_lane_free or facts.right_lane_free else 0.2,
        kind_bonus=KIND_BONUS.get(facts.kind, 0.0),
        time_gap_s=time_gap,
        ttc_s=ttc,
    )


def _rationale(facts: SceneFacts, terms: Risk, conservative: bool, overtake: bool) -> str:
    n = facts.n_vehicles_50m
    parts = [f"{n or 'no'} vehicle{'' if n == 1 else 's'} within 50 m"]
    if facts.nearest_ahead_gap_m is None:
        parts.append(f"no leader within {GAP_HORIZON_M:g} m")
    else:
        leader = f"leader {facts.nearest_ahead_gap_m:.0f} m ahead ({terms.time_gap_s:.1f} s)"
        if terms.ttc_s is not None:
            leader += f" closing at {-(facts.nearest_ahead_rel_speed_mps or 0.0):.1f} m/s"
        parts.append(leader)
    if facts.left_lane_free and facts.right_lane_free:
        parts.append("both neighbour lanes free")
    elif facts.left_lane_free:
        parts.append("left lane free")
    elif facts.right_lane_free:
        parts.append("right lane free")
    elif facts.lane_count > 1:
        parts.append("neighbour lanes blocked")
    else:
        parts.append("single lane")
    where = {"merge": "At a merge, ", "roundabout": "In a roundabout, "}.get(facts.kind, "")
    if conservative:
        action = "keep a safe distance and drive smoothly"
    else:
        action = "overtake and make progress" if overtake else "make progress"
    sentence = f"{where}{', '.join(parts)}: {action}."
    return sentence[0].upper() + sentence[1:]


def label(facts: SceneFacts, conservative_at: float = CONSERVATIVE_AT,
          lean: Callable[[float, bool], float] | None = None) -> dict[str, Any]:
    """The labelled answer for ``facts``: deterministic, valid for ``parse_answer``.

    See the module docstring (and ``fewshot_dataset/README.md``) for the rule. ``conservative_at``:
    the risk from which the answer is conservative (the oracle moves it away from the style in
    force, ``judges.conservative_at``); severity and freedom are measured from it. ``lean``: maps
    (severity or freedom, conservative) to the value the factors grow with (the oracle leans them
    towards a passenger's preference, ``preference.sureness``); None: as measured.
    """
    if not 0.0 < conservative_at < 1.0:
        raise ValueError(f"conservative_at must lie in (0, 1), got {conservative_at!r}")
    terms = risk_terms(facts)
    risk = terms.risk
    boxed = terms.boxed_in > 0
    adjustments: list[dict[str, Any]] = []

    def adjust(weight: str, level: str, value: float) -> None:
        adjustments.append({"weight": weight, "level": level, "factor": level_factor(level, value)})

    overtake = False
    if risk >= conservative_at:
        style = "conservative"
        c = (risk - conservative_at) / (1.0 - conservative_at)
        c = lean(c, True) if lean else c
        adjust("w_coll", "I", 1.5 + 1.5 * c)
        adjust("w_lon", "I", 1.5 + 1.0 * c)
        adjust("w_dis", "III", 0.9 - 0.5 * c)
        if boxed:
            adjust("w_lat", "II", 1.2 + 0.2 * c)
        if facts.kind == "roundabout":
            adjust("w_cent", "I", 1.5 + 1.0 * c)
    else:
        style = "aggressive"
        f = (conservative_at - risk) / conservative_at
        f = lean(f, False) if lean else f
        adjust("w_speed", "I", 1.5 + 1.5 * f)
        adjust("w_dis", "II", 1.0 + 0.4 * f)
        overtake = facts.nearest_ahead_gap_m is not None and (
            facts.left_lane_free or facts.right_lane_free
        )
        if overtake:
            adjust("w_lat", "III", 0.9 - 0.4 * f)
    return {
        "style": style,
        "adjustments": adjustments,
        "rationale": _rationale(facts, terms, style == "conservative", overtake),
    }
