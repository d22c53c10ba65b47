"""What the style service publishes: the weight updates the planner's gate applies, every
decision (accepted or not) and the stream's counters.

The planner validates every update again through :func:`services.common.weights.apply`, the
single gate for weight semantics; these types check only what decoding can.
"""

from __future__ import annotations

import msgspec

from services.common.contract.checks import check_adjustment_factors, check_finite
from services.common.weights import STYLES, Adjustment

class WeightUpdate(msgspec.Struct, frozen=True):
    """An accepted adjustment set for the scorer (style, every 5 s sim time).

    Reset-then-adjust: the planner computes base × factors; ``seq`` grows by one per update.
    ``source``: who produced it, e.g. ``"style/mock"`` or ``"manual"``.
    """

    seq: int
    sim_time_s: float
    style: str
    adjustments: list[Adjustment]
    source: str

    def __post_init__(self) -> None:
        check_finite("WeightUpdate.sim_time_s", self.sim_time_s)
        if self.style not in STYLES:
            raise ValueError(f"WeightUpdate.style {self.style!r} not one of {', '.join(STYLES)}")
        check_adjustment_factors("WeightUpdate", self.adjustments)


class StyleDecision(msgspec.Struct, frozen=True):
    """Every style-stream answer, accepted or not (style, every 5 s sim time).

    ``latency_s``: wall-clock time of the backend request. ``prompt_hash``: hash of the
    rendered prompt (reproducibility). ``style`` is empty when the answer had none.
    An accepted decision has a known style and an empty ``rejection_reason``. ``held``: an
    accepted answer calling for the aggressive style while the conservative one is in force, not
    yet confirmed by the answers after it (the stream's ``switch_after``), so no weight update was
    sent for it.
    """

    seq: int
    sim_time_s: float
    style: str
    adjustments: list[Adjustment]
    rationale: str
    backend: str
    model: str
    prompt_hash: str
    latency_s: float
    raw_answer: str
    question: str
    accepted: bool
    rejection_reason: str = ""
    held: bool = False

    def __post_init__(self) -> None:
        check_finite("StyleDecision", self.sim_time_s, self.latency_s)
        if self.latency_s < 0:
            raise ValueError("StyleDecision.latency_s must be non-negative")
        check_adjustment_factors("StyleDecision", self.adjustments)
        if self.style and self.style not in STYLES:
            raise ValueError(f"StyleDecision.style {self.style!r} not one of {', '.join(STYLES)}")
        if self.accepted and (not self.style or self.rejection_reason):
            raise ValueError("an accepted StyleDecision needs a style and no rejection_reason")
        if self.held and not self.accepted:
            raise ValueError("a held StyleDecision must be an accepted one")


class StyleStatus(msgspec.Struct, frozen=True):
    """Counters of the style stream (style, every tick).

    ``ticks``: periods elapsed; ``requests``: backend requests started; ``skipped``: ticks
    that found a request still in flight; ``abandoned``: requests past their timeout;
    ``accepted``/``rejected``: answers; ``rejections``: rejected answers by reason code;
    ``held``: accepted answers held back until the next ones confirm their style switch;
    ``switches``: weight updates that changed the style in force; ``preference``: the passenger's
    preference in force ("" for none).
    """

    sim_time_s: float
    ticks: int
    requests: int
    skipped: int
    abandoned: int
    accepted: int
    rejected: int
    rejections: dict[str, int]
    backend: str
    held: int = 0
    switches: int = 0
    preference: str = ""

    def __post_init__(self) -> None:
        check_finite("StyleStatus.sim_time_s", self.sim_time_s)
        counts = (self.ticks, self.requests, self.skipped, self.abandoned, self.accepted, self.rejected,
                  self.held, self.switches)
        if min(counts) < 0 or min(self.rejections.values(), default=0) < 0:
            raise ValueError("StyleStatus counters must be non-negative")


class Preference(msgspec.Struct, frozen=True):
    """A passenger's preference for how the car drives (``passenger/preference``), e.g.
    "relaxed" or "in a hurry"; an empty ``text`` clears it. ``seq`` grows by one per message.
    The style service takes it into the prompt from its next request on
    (:mod:`services.style.preference`)."""

    seq: int
    text: str

    def __post_init__(self) -> None:
        try:
            check_preference_text(self.text)
        except ValueError as err:
            raise ValueError(f"Preference.text: {err}") from None


#: The longest preference text taken (characters).
MAX_PREFERENCE_CHARS = 200


def check_preference_text(text: object) -> str:
    """``text`` stripped, or a ValueError saying why not: a string of at most
    :data:`MAX_PREFERENCE_CHARS` printable characters (an empty one clears the preference)."""
    if not isinstance(text, str):
        raise ValueError(f"a preference is a text, got {type(text).__name__}")
    text = text.strip()
    if len(text) > MAX_PREFERENCE_CHARS:
        raise ValueError(f"a preference has at most {MAX_PREFERENCE_CHARS} characters, got {len(text)}")
    if not text.isprintable():
        raise ValueError("a preference may not hold control characters")
    return text
