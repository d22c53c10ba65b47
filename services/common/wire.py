"""Bus message types beyond the scene and control (see :mod:`services.common.messages`).

Same contract as ``messages.py``: frozen ``msgspec.Struct`` s, msgpack on the bus, the
encoding tagged ``<TypeName>/v<SCHEMA_VERSION>``; ``__post_init__`` rejects non-finite
floats and inconsistent shapes so that a decoded message can be trusted. Which topic
carries which type is written down in :mod:`services.common.keyexprs`.

Weight *semantics* (level ranges, ``w_coll`` never lowered) are not checked here: the
planner runs every update through :func:`services.common.weights.apply`, the single gate,
and reports its reason when it rejects one.
"""

from __future__ import annotations

import math

import msgspec

from services.common.messages import _check_finite, _check_points
from services.common.weights import STYLES, Adjustment

#: JPEG files start with the SOI marker.
_JPEG_SOI = b"\xff\xd8"

#: Largest camera image accepted on the bus or sent to a VLM backend: 8 MiB of JPEG and at
#: most 4096 px a side (the default frame is 560x560, ~50 kB). Larger frames are rejected
#: with one line, never decoded (a small JPEG can declare a huge size: a decompression bomb).
MAX_IMAGE_BYTES = 8 * 1024 * 1024
MAX_IMAGE_SIDE_PX = 4096

#: Start-of-frame markers (SOF0..SOF15 without DHT C4, JPG C8, DAC CC): they carry the size.
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` in pixels from a JPEG's frame header, without decoding it.

    None when ``data`` is not a JPEG or its header ends before a start-of-frame marker.
    """
    if not data.startswith(_JPEG_SOI):
        return None
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            return None
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if marker in _SOF_MARKERS:
            if i + 9 > n:
                return None
            height = int.from_bytes(data[i + 5 : i + 7], "big")
            width = int.from_bytes(data[i + 7 : i + 9], "big")
            return width, height
        if length < 2:
            return None
        i += 2 + length
    return None


def check_image_size(name: str, jpeg: bytes) -> None:
    """Raise ValueError (one line) if ``jpeg`` exceeds :data:`MAX_IMAGE_BYTES` or its header
    declares a side over :data:`MAX_IMAGE_SIDE_PX`."""
    if len(jpeg) > MAX_IMAGE_BYTES:
        raise ValueError(
            f"{name} is {len(jpeg) / 2**20:.1f} MiB, over the {MAX_IMAGE_BYTES // 2**20} MiB "
            "image limit"
        )
    size = jpeg_size(jpeg)
    if size is not None and max(size) > MAX_IMAGE_SIDE_PX:
        raise ValueError(
            f"{name} is {size[0]}x{size[1]} px, over the {MAX_IMAGE_SIDE_PX} px a side image limit"
        )


def _check_weights(name: str, weights: dict[str, float]) -> None:
    for weight, value in weights.items():
        if not math.isfinite(value):
            raise ValueError(f"{name}: weight {weight} must be finite, got {value!r}")


def _check_adjustment_factors(name: str, adjustments: list[Adjustment]) -> None:
    for adj in adjustments:
        if not math.isfinite(adj.factor):
            raise ValueError(f"{name}: factor for {adj.weight} must be finite, got {adj.factor!r}")


class CameraFrame(msgspec.Struct, frozen=True):
    """One rendered camera image of step ``step`` (sim, ~1 Hz), JPEG-encoded.

    ``width``/``height`` are the image size in pixels (560×560 by default). At most
    :data:`MAX_IMAGE_BYTES` of JPEG and :data:`MAX_IMAGE_SIDE_PX` a side (declared and in the
    JPEG header).
    """

    step: int
    sim_time_s: float
    jpeg: bytes
    width: int
    height: int

    def __post_init__(self) -> None:
        _check_finite("CameraFrame.sim_time_s", self.sim_time_s)
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"CameraFrame size must be positive, got {self.width}x{self.height}")
        if not self.jpeg.startswith(_JPEG_SOI):
            raise ValueError("CameraFrame.jpeg is not a JPEG (missing FF D8 start marker)")
        if self.width > MAX_IMAGE_SIDE_PX or self.height > MAX_IMAGE_SIDE_PX:
            raise ValueError(
                f"CameraFrame size {self.width}x{self.height} is over the "
                f"{MAX_IMAGE_SIDE_PX} px a side image limit"
            )
        check_image_size("CameraFrame.jpeg", self.jpeg)


class EpisodeSummary(msgspec.Struct, frozen=True):
    """Outcome of one closed-loop episode (sim, once at its end).

    ``reason``: why it ended, e.g. ``"crashed"``, ``"time_limit"``, ``"offroad"``, ``"stopped"``.
    ``control_age_ms``: per step whose control arrived, scene published → its control received
    (wall clock, at the sim). ``plan_age_s``: per such step, the age of the plan that control
    followed (``Control.plan_age_s``). ``stale_plans``: steps whose control braked along the
    fallback for want of a fresh plan (``Control.stale_plan``). ``sim_overruns``: real time, steps
    whose scene the sim itself published too late to leave the planner ``--answer-grace-s`` before
    the tick (its own step, scene and camera took most of a period); it then waits that long.
    ``refused``: what the sim turned away this episode, by reason: ``control_ahead`` (a control
    for a step not yet published: no planner sends one), ``control_stale`` (an answer to an
    earlier step, e.g. to a re-sent scene: normal), ``control_<drop kind>`` (failed to decode).
    """

    scenario: str
    seed: int
    steps: int
    sim_time_s: float
    crashed: bool
    offroad: bool
    deadline_misses: int
    reason: str
    control_age_ms: list[float] = msgspec.field(default_factory=list)
    plan_age_s: list[float] = msgspec.field(default_factory=list)
    stale_plans: int = 0
    sim_overruns: int = 0
    refused: dict[str, int] = msgspec.field(default_factory=dict)

    def __post_init__(self) -> None:
        _check_finite("EpisodeSummary.sim_time_s", self.sim_time_s, *self.control_age_ms, *self.plan_age_s)
        if self.steps < 0 or self.deadline_misses < 0 or self.stale_plans < 0:
            raise ValueError("EpisodeSummary counts must be non-negative")


def candidate_kind(index: int, n: int, escape_count: int, fallback_count: int) -> str:
    """Which part of a candidate set of ``n`` candidate ``index`` is: "own" (the proposer's),
    "escape" (the ``escape_count`` after them) or "fallback" (the last ``fallback_count``)."""
    if index >= n - fallback_count:
        return "fallback"
    return "escape" if index >= n - fallback_count - escape_count else "own"


class PlanMessage(msgspec.Struct, frozen=True):
    """One planner cycle (10 Hz): every candidate, its cost breakdown and the choice.

    ``candidates``: (n_anchors, T, 2) ego frame of ``step``, metres, points every ``dt_s``.
    ``costs``: per cost term (``c_coll``, ``c_lat``, …, and ``C_total``) one value per
    candidate. ``weights``: the scorer weights used. ``cycle_latency_ms``: scene received →
    control published, wall clock (in real-time mode, where the control does not wait for the
    plan: the planning worker's propose + score + track of that scene). ``fallback_count``: the last that many candidates are the
    proposer's fallbacks (braking members appended to a learned set; 0 for FTS). ``escape_count``:
    the that many candidates before the fallbacks are its escapes (MOBIL-gated lane changes).
    ``back_off``: the ego executed a back-off this cycle (``planner.backoff``: straight backwards,
    away from a car reversing into it), not candidate ``selected``.
    """

    step: int
    sim_time_s: float
    candidates: list[list[tuple[float, float]]]
    costs: dict[str, list[float]]
    selected: int
    weights: dict[str, float]
    style: str
    cycle_latency_ms: float
    planner: str
    dt_s: float = 0.5
    fallback_count: int = 0
    escape_count: int = 0
    back_off: bool = False
    #: the sampler setting of this cycle (``planner.realtime.level_name``, e.g. "ddim-10x8"; "" for FTS)
    sampler: str = ""
    #: the planner runs a faster sampler than configured because the configured one could not keep up
    degraded: bool = False
    #: the target speed of the style in force (m/s, ``planner.style_costs.target_speed``); 0: no style
    target_speed_mps: float = 0.0
    #: what the planner turned away since it started, by reason: weight updates by the style gate's
    #: codes (``stale_seq``, ``seq_jump``, …) and samples that failed to decode (``<topic> <drop kind>``)
    refused: dict[str, int] = msgspec.field(default_factory=dict)

    @property
    def fallback(self) -> bool:
        """The selected candidate is a fallback."""
        return self._selected_kind() == "fallback"

    @property
    def escape(self) -> bool:
        """The selected candidate is an escape."""
        return self._selected_kind() == "escape"

    def _selected_kind(self) -> str:
        return candidate_kind(self.selected, len(self.candidates), self.escape_count, self.fallback_count)

    def __post_init__(self) -> None:
        _check_finite("PlanMessage", self.sim_time_s, self.cycle_latency_ms, self.dt_s, self.target_speed_mps)
        if self.target_speed_mps < 0:
            raise ValueError(f"PlanMessage.target_speed_mps must be >= 0, got {self.target_speed_mps}")
        n = len(self.candidates)
        if n == 0:
            raise ValueError("PlanMessage needs at least one candidate")
        for points in self.candidates:
            if not points:
                raise ValueError("PlanMessage candidate has no points")
            _check_points("PlanMessage candidate", points)
        if not 0 <= self.selected < n:
            raise ValueError(f"PlanMessage.selected {self.selected} out of range 0..{n - 1}")
        if not 0 <= self.fallback_count < n:
            raise ValueError(f"PlanMessage.fallback_count {self.fallback_count} out of range 0..{n - 1}")
        if not 0 <= self.escape_count < n - self.fallback_count:
            raise ValueError(f"PlanMessage.escape_count {self.escape_count} out of range "
                             f"0..{n - self.fallback_count - 1}")
        if "C_total" not in self.costs:
            raise ValueError("PlanMessage.costs must include C_total")
        for term, values in self.costs.items():
            if len(values) != n:
                raise ValueError(
                    f"PlanMessage.costs[{term!r}] has {len(values)} values for {n} candidates"
                )
            _check_finite(f"PlanMessage.costs[{term!r}]", *values)
        _check_weights("PlanMessage", self.weights)
        if self.dt_s <= 0:
            raise ValueError("PlanMessage.dt_s must be positive")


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
        _check_finite("WeightUpdate.sim_time_s", self.sim_time_s)
        if self.style not in STYLES:
            raise ValueError(f"WeightUpdate.style {self.style!r} not one of {', '.join(STYLES)}")
        _check_adjustment_factors("WeightUpdate", self.adjustments)


class StyleDecision(msgspec.Struct, frozen=True):
    """Every style-stream answer, accepted or not (style, every 5 s sim time).

    ``latency_s``: wall-clock time of the backend request. ``prompt_hash``: hash of the
    rendered prompt (reproducibility). ``style`` is empty when the answer had none.
    An accepted decision has a known style and an empty ``rejection_reason``.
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

    def __post_init__(self) -> None:
        _check_finite("StyleDecision", self.sim_time_s, self.latency_s)
        if self.latency_s < 0:
            raise ValueError("StyleDecision.latency_s must be non-negative")
        _check_adjustment_factors("StyleDecision", self.adjustments)
        if self.style and self.style not in STYLES:
            raise ValueError(f"StyleDecision.style {self.style!r} not one of {', '.join(STYLES)}")
        if self.accepted and (not self.style or self.rejection_reason):
            raise ValueError("an accepted StyleDecision needs a style and no rejection_reason")


class WeightsInForce(msgspec.Struct, frozen=True):
    """The weights the planner applies now (planner queryable ``planner/weights``).

    ``seq``/``style`` of the update in force; ``seq == -1`` and ``style == ""`` mean base
    weights. ``age_s``: sim seconds since that update arrived, None when at base weights.
    """

    weights: dict[str, float]
    style: str
    seq: int
    age_s: float | None = None

    def __post_init__(self) -> None:
        _check_weights("WeightsInForce", self.weights)
        if self.age_s is not None:
            _check_finite("WeightsInForce.age_s", self.age_s)


class StyleStatus(msgspec.Struct, frozen=True):
    """Counters of the style stream (style, every tick).

    ``ticks``: periods elapsed; ``requests``: backend requests started; ``skipped``: ticks
    that found a request still in flight; ``abandoned``: requests past their timeout;
    ``accepted``/``rejected``: answers; ``rejections``: rejected answers by reason code.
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

    def __post_init__(self) -> None:
        _check_finite("StyleStatus.sim_time_s", self.sim_time_s)
        counts = (self.ticks, self.requests, self.skipped, self.abandoned, self.accepted, self.rejected)
        if min(counts) < 0 or min(self.rejections.values(), default=0) < 0:
            raise ValueError("StyleStatus counters must be non-negative")
