"""The planner's gate for style updates: validate, apply reset-then-adjust, expire.

The slow style service may only *adjust* weights; this fast, simple, checked component
applies them (cf. Autoware's planning_validator). Every update is validated again on
receipt through :func:`services.common.weights.apply` — the whole update or nothing — and
the weights fall back to base when no update arrived for ``ttl_s`` (sim time).
"""

from __future__ import annotations

import collections
import logging

from services.common import weights as W
from services.common.wire import WeightUpdate

log = logging.getLogger(__name__)

DEFAULT_TTL_S = 15.0  # three 5 s style periods


class StyleGate:
    def __init__(self, ttl_s: float = DEFAULT_TTL_S) -> None:
        if ttl_s <= 0:
            raise ValueError(f"ttl_s must be positive, got {ttl_s}")
        self.ttl_s = ttl_s
        self.weights: dict[str, float] = W.base_weights()
        self.style: str | None = None
        self.seq = -1
        self.updated_at_s: float | None = None
        self.accepted = 0
        self.rejected: collections.Counter[str] = collections.Counter()
        self.expired = 0

    def reset(self) -> None:
        """Back to base weights (new episode, or TTL)."""
        self.weights = W.base_weights()
        self.style = None
        self.seq = -1
        self.updated_at_s = None

    def apply(self, update: WeightUpdate, now_s: float) -> str | None:
        """Apply ``update`` at sim time ``now_s``; returns None or the rejection reason."""
        try:
            if not isinstance(update.style, str) or update.style not in W.STYLES:
                reason = f"unknown style {update.style!r}"
            else:
                try:
                    new = W.apply(W.BASE_WEIGHTS, update.adjustments)
                except W.WeightUpdateError as err:
                    reason = err.reason
                else:
                    self.weights, self.style, self.seq = new, update.style, update.seq
                    self.updated_at_s = now_s
                    self.accepted += 1
                    return None
        except Exception as err:  # noqa: BLE001 - a malformed update is rejected, never raised
            reason = f"malformed update ({type(err).__name__}: {err})"
        self.rejected[reason.split(" (")[0]] += 1
        log.warning("weight update %r rejected: %s", getattr(update, "seq", None), reason)
        return reason

    def tick(self, now_s: float) -> None:
        """Expire the update after ``ttl_s``; a clock going backwards (new episode) resets."""
        if self.updated_at_s is None:
            return
        age = now_s - self.updated_at_s
        if age < 0 or age > self.ttl_s:
            if age > self.ttl_s:
                self.expired += 1
                log.info("no style update for %.1f s: back to base weights", age)
            self.reset()

    def age_s(self, now_s: float) -> float | None:
        return None if self.updated_at_s is None else max(now_s - self.updated_at_s, 0.0)
