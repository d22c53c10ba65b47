"""The layout of a candidate set: the proposer's own candidates (with their pace variants), then
its escapes, then its fallbacks, so that two counts tell which part a candidate is in
(``PlanMessage.escape_count`` and ``fallback_count`` carry them on the bus)."""

from __future__ import annotations

from services.common.contract.plan import PlanMessage


def candidate_kind(index: int, n: int, escape_count: int, fallback_count: int) -> str:
    """Which part of a candidate set of ``n`` candidate ``index`` is: "own" (the proposer's),
    "escape" (the ``escape_count`` after them) or "fallback" (the last ``fallback_count``)."""
    if index >= n - fallback_count:
        return "fallback"
    return "escape" if index >= n - fallback_count - escape_count else "own"


def selected_kind(plan: PlanMessage) -> str:
    """:func:`candidate_kind` of the candidate ``plan`` selected."""
    return candidate_kind(plan.selected, len(plan.candidates), plan.escape_count, plan.fallback_count)
