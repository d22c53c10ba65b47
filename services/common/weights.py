"""Scorer weights and the reset-then-adjust contract (paper Table "cost").

The style service *produces* adjustments, the planner *applies* them; both go through
:func:`apply`, which is the single gate: it validates the whole update and either returns
the new weights or raises :class:`WeightUpdateError` with a reason. Nothing half-applies.

Reset-then-adjust: every update starts from the base weights; a weight absent from the
update keeps its base value. ``w_coll`` may only be raised, never lowered below base.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import msgspec

#: Base weights of the rule-based scorer (paper Table "cost", left).
BASE_WEIGHTS: dict[str, float] = {
    "w_coll": 5.0,
    "w_dev": 3.5,
    "w_dis": 1.5,
    "w_speed": 2.5,
    "w_lat": 1.5,
    "w_lon": 4.5,
    "w_cent": 3.0,
}

WEIGHT_NAMES: tuple[str, ...] = tuple(BASE_WEIGHTS)
SAFETY_WEIGHTS: tuple[str, ...] = ("w_coll", "w_dev", "w_dis", "w_speed")
COMFORT_WEIGHTS: tuple[str, ...] = ("w_lat", "w_lon", "w_cent")

#: Adjustment factor range per level (paper Table "cost", right), inclusive.
LEVEL_RANGES: dict[str, tuple[float, float]] = {
    "I": (1.5, 3.0),
    "II": (1.0, 1.4),
    "III": (0.1, 0.9),
}

STYLES: tuple[str, ...] = ("aggressive", "conservative")

#: Weights whose value may never drop below base.
NEVER_LOWERED: tuple[str, ...] = ("w_coll",)


#: Machine codes of a :class:`WeightUpdateError` (a fixed set: counters keyed by them stay small).
UPDATE_ERROR_CODES: tuple[str, ...] = (
    "malformed", "unknown_weight", "duplicate_weight", "unknown_level", "not_finite",
    "out_of_range", "lowers_w_coll", "bad_base",
)


class WeightUpdateError(ValueError):
    """An adjustment set was rejected as a whole; ``reason`` is one short line, ``code`` one
    of :data:`UPDATE_ERROR_CODES`."""

    def __init__(self, reason: str, code: str = "malformed") -> None:
        super().__init__(reason)
        self.reason = reason
        self.code = code


class Adjustment(msgspec.Struct, frozen=True):
    """Scale one weight by ``factor``, which must lie in ``LEVEL_RANGES[level]``."""

    weight: str
    level: str
    factor: float


def check_adjustments(adjustments: Iterable[Adjustment]) -> list[Adjustment]:
    """Validate a whole adjustment set; return it as a list or raise WeightUpdateError."""
    checked: list[Adjustment] = []
    seen: set[str] = set()
    if isinstance(adjustments, (str, bytes)) or not isinstance(adjustments, Iterable):
        raise WeightUpdateError(f"adjustments must be a list, got {type(adjustments).__name__}")
    for i, adj in enumerate(adjustments):
        if not isinstance(adj, Adjustment):
            raise WeightUpdateError(f"adjustment #{i} is a {type(adj).__name__}, not an Adjustment")
        if not isinstance(adj.weight, str) or adj.weight not in BASE_WEIGHTS:
            raise WeightUpdateError(
                f"unknown weight {adj.weight!r} (valid: {', '.join(WEIGHT_NAMES)})", "unknown_weight"
            )
        if adj.weight in seen:
            raise WeightUpdateError(f"weight {adj.weight!r} adjusted twice", "duplicate_weight")
        seen.add(adj.weight)
        if not isinstance(adj.level, str) or adj.level not in LEVEL_RANGES:
            raise WeightUpdateError(
                f"unknown level {adj.level!r} for {adj.weight} (valid: I, II, III)", "unknown_level"
            )
        factor = adj.factor
        if isinstance(factor, bool) or not isinstance(factor, (int, float)):
            raise WeightUpdateError(f"factor for {adj.weight} is not a number: {factor!r}")
        if isinstance(factor, int) and not -1e300 < factor < 1e300:  # float() would overflow
            raise WeightUpdateError(f"factor for {adj.weight} is not finite: an integer too large", "not_finite")
        if not math.isfinite(factor):
            raise WeightUpdateError(f"factor for {adj.weight} is not finite: {factor!r}", "not_finite")
        low, high = LEVEL_RANGES[adj.level]
        if not low <= factor <= high:
            raise WeightUpdateError(
                f"factor {factor} for {adj.weight} outside level {adj.level} range "
                f"{low}-{high}", "out_of_range",
            )
        if adj.weight in NEVER_LOWERED and factor < 1.0:
            raise WeightUpdateError(f"{adj.weight} may not be lowered (factor {factor})", "lowers_w_coll")
        checked.append(adj)
    return checked


def apply(
    base: Mapping[str, float], adjustments: Iterable[Adjustment]
) -> dict[str, float]:
    """Reset-then-adjust: ``base`` × factors; an absent weight keeps its base value.

    Raises WeightUpdateError (and returns nothing) if any adjustment is invalid.
    """
    if set(base) != set(BASE_WEIGHTS):
        raise WeightUpdateError(
            f"base weights must name exactly {', '.join(WEIGHT_NAMES)}", "bad_base"
        )
    checked = check_adjustments(adjustments)
    weights = {name: float(base[name]) for name in WEIGHT_NAMES}
    for adj in checked:
        weights[adj.weight] = float(base[adj.weight]) * float(adj.factor)
    for name in NEVER_LOWERED:
        if weights[name] < BASE_WEIGHTS[name]:
            raise WeightUpdateError(f"{name} would drop below base ({weights[name]})", "lowers_w_coll")
    return weights


def base_weights() -> dict[str, float]:
    """A fresh copy of the base weights."""
    return dict(BASE_WEIGHTS)
