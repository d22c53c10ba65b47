"""The planner's gate for style updates: validate, apply reset-then-adjust, expire.

The slow style service may only *adjust* weights; this fast, simple, checked component
applies them (cf. Autoware's planning_validator). Every update is validated again on
receipt through :func:`services.common.weights.apply` — the whole update or nothing — and
the weights fall back to base when no update arrived for ``ttl_s`` (sim time).

Only the next few updates in sequence are taken: ``seq`` must lie in (last accepted,
last accepted + :data:`MAX_SEQ_STEP`]. A replayed or out-of-order update is rejected
(``stale_seq``) and does not renew the TTL; a jump further ahead is rejected (``seq_jump``),
so one forged update with a huge ``seq`` cannot lock the real stream out. The last accepted
``seq`` outlives a reset to base weights (TTL, or :meth:`StyleGate.reset` by the planner when
its :class:`~services.common.contract.scene.EpisodeTracker` sees a new episode); while the weights are at base, a
small ``seq`` (a restarted style service counts from 1) and two updates in a row after a
refused one (a stream that lost more than the step, or a planner joining a running one) are
taken too. The bus lets only the style service publish ``style/weights``
(:mod:`services.common.bus.trust`); this check is the gate's own, behind it. Content is checked
before order. Rejections are counted by code (:data:`REJECTION_CODES`, a fixed set)
and logged the first time per code, then at most once every :data:`LOG_EVERY_S` seconds with
the number held back.
"""

from __future__ import annotations

import collections
import logging
import time

from services.common import weights
from services.common.contract.style import WeightUpdate

log = logging.getLogger(__name__)

DEFAULT_TTL_S = 15.0  # three 5 s style periods

#: Why the gate refused an update: the weights contract's codes plus its own.
REJECTION_CODES: tuple[str, ...] = ("stale_seq", "seq_jump", "unknown_style", *weights.UPDATE_ERROR_CODES)
#: How far past the last accepted ``seq`` an update may be (updates the planner never got).
MAX_SEQ_STEP = 64
#: A rejection code already logged is logged again at most this often (wall clock, seconds).
LOG_EVERY_S = 10.0


class StyleGate:
    def __init__(self, ttl_s: float = DEFAULT_TTL_S) -> None:
        if ttl_s <= 0:
            raise ValueError(f"ttl_s must be positive, got {ttl_s}")
        self.ttl_s = ttl_s
        self.weights: dict[str, float] = weights.base_weights()
        self.style: str | None = None
        self.seq = -1
        self.last_seq = -1  # the last accepted seq; survives reset()
        self._refused_seq: int | None = None  # the seq of the last update refused for its order
        self.updated_at_s: float | None = None
        self.accepted = 0
        self.rejected: collections.Counter[str] = collections.Counter()  # by REJECTION_CODES
        self.expired = 0
        self._logged_at: dict[str, float] = {}
        self._held_back: collections.Counter[str] = collections.Counter()

    def reset(self) -> None:
        """Back to base weights (new episode, or TTL)."""
        self.weights = weights.base_weights()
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
            elif not isinstance(update.style, str) or update.style not in weights.STYLES:
                code, reason = "unknown_style", f"unknown style {update.style!r}"
            else:
                try:
                    new = weights.apply(weights.BASE_WEIGHTS, update.adjustments)
                except weights.WeightUpdateError as err:
                    code, reason = err.code, err.reason
                else:
                    order = self._order(seq)
                    if order is None:
                        self.weights, self.style, self.seq = new, update.style, seq
                        self.last_seq, self._refused_seq = seq, None
                        self.updated_at_s = now_s
                        self.accepted += 1
                        return None
                    code, reason = order
                    self._refused_seq = seq
        except Exception as err:  # noqa: BLE001 - a malformed update is rejected, never raised
            reason = f"malformed update ({type(err).__name__}: {err})"
        if code not in REJECTION_CODES:
            code = "malformed"
        self.rejected[code] += 1
        self._log_rejection(code, getattr(update, "seq", None), reason)
        return reason

    def _order(self, seq: int) -> tuple[str, str] | None:
        """None when ``seq`` may follow the last accepted one, else (code, reason)."""
        last = self.last_seq
        if last < seq <= last + MAX_SEQ_STEP:
            return None
        if self.updated_at_s is None:  # on base weights: a restarted or a re-found stream
            if 0 < seq <= MAX_SEQ_STEP or (self._refused_seq is not None and seq == self._refused_seq + 1):
                return None
        if seq <= last:
            return "stale_seq", f"seq {seq} not after {last}, the last accepted (replayed or out of order)"
        return "seq_jump", f"seq {seq} more than {MAX_SEQ_STEP} after {last}, the last accepted"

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
        """Expire the update after ``ttl_s`` (sim time ``now_s`` of the same episode: a new one is
        the planner's to tell, with :meth:`reset`)."""
        if self.updated_at_s is None:
            return
        age = now_s - self.updated_at_s
        if age > self.ttl_s:
            self.expired += 1
            log.info("no style update for %.1f s: back to base weights", age)
            self.reset()

    def age_s(self, now_s: float) -> float | None:
        return None if self.updated_at_s is None else max(now_s - self.updated_at_s, 0.0)
