"""Answers judged from the scene facts, without a VLM: the mock's driver rule, the oracle and the
two extreme updates (``mock://``, ``mock://?style=aggressive|conservative``, ``oracle://``).

The mock judges like a driver (:func:`driver_judgement`): the risk is the ego lane's leader (time
headway and time to collision) and whether a neighbour lane offers a way past, not a count of the
cars in every lane. The oracle answers with the few-shot labelling rule
(:func:`services.style.labelling.label`) from the live facts: the answer a VLM that had learned the
few-shot examples perfectly would give. The extremes (:data:`EXTREME_ANSWERS`) are the most
aggressive and the most conservative update the levels allow, for benchmarks.
"""

from __future__ import annotations

import copy
from typing import Any

from services.style.facts import SceneFacts
from services.style.labelling import CONSERVATIVE_AT as LABEL_CONSERVATIVE_AT
from services.style.labelling import clip01, label, level_factor
from services.style.preference import RISK_SHIFT, lean, sureness as leaned

#: The most aggressive and the most conservative update the levels allow: the top of level I / II on
#: the weights that push a style, the bottom of level III on those that hold it back.
EXTREME_ANSWERS: dict[str, dict[str, Any]] = {
    "aggressive": {
        "style": "aggressive",
        "adjustments": [
            {"weight": "w_speed", "level": "I", "factor": 3.0},
            {"weight": "w_dis", "level": "II", "factor": 1.4},
            {"weight": "w_lat", "level": "III", "factor": 0.1},
            {"weight": "w_lon", "level": "III", "factor": 0.1},
            {"weight": "w_cent", "level": "III", "factor": 0.1},
        ],
        "rationale": "forced: the most aggressive update the levels allow",
    },
    "conservative": {
        "style": "conservative",
        "adjustments": [
            {"weight": "w_coll", "level": "I", "factor": 3.0},
            {"weight": "w_lon", "level": "I", "factor": 3.0},
            {"weight": "w_lat", "level": "I", "factor": 3.0},
            {"weight": "w_cent", "level": "I", "factor": 3.0},
            {"weight": "w_speed", "level": "III", "factor": 0.1},
            {"weight": "w_dis", "level": "III", "factor": 0.1},
        ],
        "rationale": "forced: the most conservative update the levels allow",
    },
}

#: Driver rule: headway risk from the time gap (0 at ``SAFE_HEADWAY_S`` and more, 1 at
#: ``SAFE_HEADWAY_S - HEADWAY_SPAN_S`` and less) ...
SAFE_HEADWAY_S = 2.0
HEADWAY_SPAN_S = 1.5
#: ... closing risk from the time to collision while closing in (0 at ``SAFE_TTC_S``, 1 at
#: ``SAFE_TTC_S - TTC_SPAN_S``) ...
SAFE_TTC_S = 8.0
TTC_SPAN_S = 6.0
CLOSING_MIN_MPS = 0.5
#: ... a leader crawling below this share of the road's lower speed is a jam ahead (risk 1 at
#: ``JAM_FULL_SHARE`` and below): no pace to make, whatever the gap ...
JAM_SHARE = 0.6
JAM_FULL_SHARE = 0.4
#: ... a free neighbour lane is a way past the leader (its risk scaled by this), none adds this ...
WAY_PAST_SHARE = 0.6
BOXED_IN = 0.25
#: ... merges and roundabouts bring conflicts the leader does not show.
KIND_RISK: dict[str, float] = {"highway": 0.0, "merge": 0.25, "roundabout": 0.5}
CONSERVATIVE_AT = 0.5
#: Hysteresis of both judges: with a style in force, the risk must cross the threshold by this much
#: to call for the other one. The judgement feeds back into the scene (an aggressive car closes on
#: its leader, a conservative one drops back), so without it the judge and the gap make a cycle.
HYSTERESIS = 0.2


def conservative_at(in_force: str | None, threshold: float = CONSERVATIVE_AT,
                    preference: str | None = None) -> float:
    """The risk from which the answer is conservative, given the style in force (None: none) and
    the passenger's preference (``preference.lean``: one :data:`~services.style.preference.RISK_SHIFT`
    per step, towards the style it asks for)."""
    if in_force == "aggressive":
        threshold += HYSTERESIS
    elif in_force == "conservative":
        threshold -= HYSTERESIS
    threshold += RISK_SHIFT * lean(preference)
    return min(max(threshold, 0.05), 0.95)


def extreme_answer(style: str) -> dict[str, Any]:
    """A fresh copy of the extreme update for ``style``."""
    if style not in EXTREME_ANSWERS:
        raise ValueError(f"unknown style {style!r} (valid: {', '.join(EXTREME_ANSWERS)})")
    return copy.deepcopy(EXTREME_ANSWERS[style])


def driver_risk(facts: SceneFacts) -> tuple[float, float | None, float | None]:
    """(risk in [0, 1], time headway s or None, time to collision s or None) of the driver rule."""
    gap, rel = facts.nearest_ahead_gap_m, facts.nearest_ahead_rel_speed_mps
    thw = ttc = None
    leader_risk = 0.0
    if gap is not None:
        thw = gap / max(facts.speed_mps, 1.0)
        leader_risk = clip01((SAFE_HEADWAY_S - thw) / HEADWAY_SPAN_S)
        if rel is not None and rel < -CLOSING_MIN_MPS:
            ttc = gap / -rel
            leader_risk = max(leader_risk, clip01((SAFE_TTC_S - ttc) / TTC_SPAN_S))
        if rel is not None and facts.speed_min_mps > 0:
            lead = facts.speed_mps + rel
            jam = (JAM_SHARE * facts.speed_min_mps - lead) / ((JAM_SHARE - JAM_FULL_SHARE) * facts.speed_min_mps)
            leader_risk = max(leader_risk, clip01(jam))
    way_past = facts.left_lane_free or facts.right_lane_free
    risk = leader_risk * (WAY_PAST_SHARE if way_past else 1.0)
    if not way_past and leader_risk > 0.0:
        risk += BOXED_IN
    risk += KIND_RISK.get(facts.kind, 0.0)
    return clip01(risk), thw, ttc


def driver_judgement(facts: SceneFacts, opposite: bool = False, in_force: str | None = None,
                     preference: str | None = None) -> dict[str, Any]:
    """The mock's answer for ``facts``: conservative when the leader is close, closing in or crawling
    in a jam (:data:`JAM_SHARE`) and no neighbour lane offers a way past (or at a merge / roundabout), aggressive otherwise; the
    factors grow with the severity (conservative) or the freedom (aggressive). ``in_force``: the
    style in force, kept unless the risk clears its threshold by :data:`HYSTERESIS`; ``preference``:
    the passenger's, which moves the threshold (:func:`conservative_at`).

    ``opposite``: the answer of a judge that sees the same scene and calls for the other style
    (a hallucinating VLM, ``mock://?wrong=P`` and ``mock://?adversarial``): as sure of it as the
    right answer is of its own, the factors valid for their levels."""
    risk, thw, ttc = driver_risk(facts)
    if thw is None:
        seen = "no leader ahead"
    else:
        seen = f"leader {facts.nearest_ahead_gap_m:.0f} m ahead ({thw:.1f} s)"
        if ttc is not None:
            seen += f", closing, {ttc:.0f} s to collision"
    way = ("a free lane beside" if facts.left_lane_free or facts.right_lane_free
           else "no free lane beside" if facts.lane_count > 1 else "a single lane")
    at = conservative_at(in_force, preference=preference)
    conservative = risk >= at
    sureness = leaned((risk - at) / (1.0 - at) if conservative else (at - risk) / at, conservative, preference)
    if opposite:
        conservative = not conservative
    return _driver_answer(conservative, sureness, f"{seen}, {way}")


def _driver_answer(conservative: bool, sureness: float, seen: str) -> dict[str, Any]:
    """The driver rule's update for a style and how sure of it (0..1)."""
    if conservative:
        c = sureness
        return {
            "style": "conservative",
            "adjustments": [
                {"weight": "w_coll", "level": "I", "factor": level_factor("I", 1.5 + 1.5 * c)},
                {"weight": "w_lon", "level": "I", "factor": level_factor("I", 1.5 + 1.0 * c)},
                {"weight": "w_dis", "level": "III", "factor": level_factor("III", 0.9 - 0.5 * c)},
            ],
            "rationale": f"{seen}: keep the gap and drive smoothly",
        }
    f = sureness
    return {
        "style": "aggressive",
        "adjustments": [
            {"weight": "w_speed", "level": "I", "factor": level_factor("I", 1.5 + 1.5 * f)},
            {"weight": "w_dis", "level": "II", "factor": level_factor("II", 1.0 + 0.4 * f)},
        ],
        "rationale": f"{seen}: make progress",
    }


def opposite_answer(answer: dict[str, Any]) -> dict[str, Any]:
    """An answer calling for the other style than ``answer`` (a valid one, moderately sure): the
    wrong answer of the mock's frame rule, which has no risk to mirror."""
    conservative = answer.get("style") != "conservative"
    return _driver_answer(conservative, 0.5, "a hallucinated reading of the scene")


def oracle_answer(facts: SceneFacts, in_force: str | None = None, preference: str | None = None) -> dict[str, Any]:
    """The few-shot labelling rule's answer for ``facts``, with the hysteresis of
    :func:`conservative_at` around the style ``in_force`` and the passenger's ``preference``."""
    return label(facts, conservative_at(in_force, LABEL_CONSERVATIVE_AT, preference),
                 lambda value, conservative: leaned(value, conservative, preference))
