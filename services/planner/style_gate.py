"""The planner's gate for style updates: validate, apply reset-then-adjust, expire.

The slow style service may only *adjust* weights; this fast, simple, checked component
applies them (cf. Autoware's planning_validator). Every update is validated again on
receipt through :func:`services.common.weights.apply` — the whole update or nothing — and
the weights fall back to base when no update arrived for ``ttl_s`` (sim time).

While an update is in force, only a newer one (higher ``seq``) replaces it: a replayed or
out-of-order update is rejected (``stale_seq``) and does not renew the TTL. Once the weights
are back to base (TTL, new episode) any ``seq`` is accepted again, as a restarted style
service counts from 1. Rejections are counted by code (:data:`REJECTION_CODES`, a fixed set)
and logged the first time per code, then at most once every :data:`LOG_EVERY_S` seconds with
the number held back.
"""

from __future__ import annotations

import collections
import logging
import time

from services.common import weights as W
from services.common.wire import WeightUpdate

log = logging.getLogger(__name__)

DEFAULT_TTL_S = 15.0  # three 5 s style periods

#: Why the gate refused an update: the weights contract's codes plus its own.
REJECTION_CODES: tuple[str, ...] = ("stale_seq", "unknown_style", *W.UPDATE_ERROR_CODES)
#: A rejection code already logged is logged again at most this often (wall clock, seconds).
LOG_EVERY_S = 10.0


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
        self.rejected: collections.Counter[str] = collections.Counter()  # by REJECTION_CODES
        self.expired = 0
        self._logged_at: dict[str, float] = {}
        self._held_back: collections.Counter[str] = collections.Counter()

    def reset(self) -> None:
        """Back to base weights (new episode, or TTL)."""
        self.weights = W.base_weights()
        self.style = None
        self.seq = -1
        self.updated_at_s = None

    def apply(self, update: WeightUpdate, now_s: float) -> str | None:
        """Apply ``update`` at sim time ``now_s``; returns None or the rejection reason."""
        code = "malformed"
        try:
            seq = update.seq
            if isinstance(seq, bool) or not isinstance(seq, int):
                reason = f"seq {seq!r} is not an integer"
            elif self.updated_at_s is not None and seq <= self.seq:
                code, reason = "stale_seq", f"seq {seq} not after {self.seq}, the update in force (replayed or out of order)"
            elif not isinstance(update.style, str) or update.style not in W.STYLES:
                code, reason = "unknown_style", f"unknown style {update.style!r}"
            else:
                try:
                    new = W.apply(W.BASE_WEIGHTS, update.adjustments)
                except W.WeightUpdateError as err:
                    code, reason = err.code, err.reason
                else:
                    self.weights, self.style, self.seq = new, update.style, seq
                    self.updated_at_s = now_s
                    self.accepted += 1
                    return None
        except Exception as err:  # noqa: BLE001 - a malformed update is rejected, never raised
            reason = f"malformed update ({type(err).__name__}: {err})"
        if code not in REJECTION_CODES:
            code = "malformed"
        self.rejected[code] += 1
        self._log_rejection(code, getattr(update, "seq", None), reason)
        return reason

    def _log_rejection(self, code: str, seq: object, reason: str) -> None:
        now = time.monotonic()
        last = self._logged_at.get(code)
        if last is not None and now - last < LOG_EVERY_S:
            self._held_back[code] += 1
            return
        held = self._held_back.pop(code, 0)
        self._logged_at[code] = now
        more = f" (and {held} more {code} since)" if held else ""
        log.warning("weight update %r rejected (%s): %s%s", seq, code, reason[:200], more)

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
