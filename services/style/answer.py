"""The style answer: its JSON schema and :func:`parse_answer`, the gate in front of the weights.

A backend's text is accepted *whole* or rejected *whole*:

1. JSON extraction — the first top-level ``{...}`` span in the text that decodes as a JSON
   object (spans containing a ``"style"`` key are preferred). Code fences and prose around the
   object are tolerated; ``NaN``/``Infinity`` literals are not JSON and are refused.
2. Schema — exactly the keys ``style``, ``adjustments``, ``rationale`` (no key twice);
   ``adjustments`` either keyed by weight, each ``null`` or exactly ``level`` and ``factor``
   (the form :func:`answer_schema` describes), or a list of objects of exactly ``weight``,
   ``level``, ``factor``; ``style`` in :data:`weights.STYLES`; ``level`` in
   :data:`weights.LEVEL_RANGES`; ``rationale`` at most :data:`MAX_RATIONALE_CHARS` characters.
3. Contract — :func:`weights.check_adjustments` then :func:`weights.apply` on the base weights
   (known weight, once each, factor inside its level range, ``w_coll`` never lowered).

The result is a :class:`Decision` or a :class:`Rejection` carrying a machine ``code`` (one of
:data:`REJECTION_CODES`) and a one-line ``reason``. :func:`parse_answer` never raises.
"""

from __future__ import annotations

import json
import logging
import math
from typing import Any

import msgspec

from services.common import weights
from services.common.weights import Adjustment, WeightUpdateError

log = logging.getLogger(__name__)

#: Longest accepted rationale (characters); the schema states the same bound.
MAX_RATIONALE_CHARS = 400
#: Longest accepted answer text (characters); longer input is rejected unread.
MAX_TEXT_CHARS = 65_536

#: Machine reason codes of a :class:`Rejection`, for counting rejections by reason.
REJECTION_CODES: tuple[str, ...] = (
    "empty",            # no text at all
    "too_long",         # text longer than MAX_TEXT_CHARS
    "malformed_json",   # no JSON object could be extracted
    "schema",           # wrong keys, types, style, level or rationale length
    "unknown_weight",   # an adjustment names a weight that does not exist
    "duplicate_weight", # the same weight adjusted twice
    "out_of_range",     # a factor outside its level's range (or not finite)
    "lowers_w_coll",    # a never-lowered weight would drop below base
    "invalid",          # rejected by the weights contract for another reason
)

_TOP_KEYS = ("style", "adjustments", "rationale")
_ADJ_KEYS = ("weight", "level", "factor")


class Decision(msgspec.Struct, frozen=True):
    """An accepted answer: every adjustment passed :func:`weights.check_adjustments`."""

    style: str
    adjustments: list[Adjustment]
    rationale: str

    def resolved_weights(self, base: dict[str, float] | None = None) -> dict[str, float]:
        """Reset-then-adjust weights for this decision (``base`` defaults to the base weights)."""
        return weights.apply(weights.BASE_WEIGHTS if base is None else base, self.adjustments)

    def to_dict(self) -> dict[str, Any]:
        """The answer as plain JSON-ready data (the wire form the backend produced)."""
        return {
            "style": self.style,
            "adjustments": [msgspec.structs.asdict(a) for a in self.adjustments],
            "rationale": self.rationale,
        }


class Rejection(msgspec.Struct, frozen=True):
    """A refused answer: ``code`` from :data:`REJECTION_CODES`, ``reason`` one line."""

    code: str
    reason: str
    excerpt: str = ""  # the first characters of the text, for logs


class _AdjustmentWire(msgspec.Struct, forbid_unknown_fields=True):
    weight: str
    level: str
    factor: float


class _AnswerWire(msgspec.Struct, forbid_unknown_fields=True):
    style: str
    adjustments: list[_AdjustmentWire]
    rationale: str


#: Grid of the factors a constrained decoder may write (the schema's ``enum``s): multiples of
#: this step inside each level's range. Grammar engines (llama.cpp/Ollama, xgrammar,
#: llguidance, OpenAI strict mode) enforce ``enum``/``const``/``anyOf`` exactly, but not all
#: of them enforce a number's ``minimum``/``maximum``. :func:`parse_answer` accepts any factor
#: inside the range, on the grid or not.
FACTOR_STEP = 0.05


def factor_grid(level: str, weight: str | None = None) -> list[float]:
    """The factors of ``level`` on the :data:`FACTOR_STEP` grid, ascending; for a weight in
    :data:`weights.NEVER_LOWERED` only those of at least 1 (may be empty)."""
    low, high = weights.LEVEL_RANGES[level]
    first, last = math.ceil(low / FACTOR_STEP - 1e-9), math.floor(high / FACTOR_STEP + 1e-9)
    grid = [round(k * FACTOR_STEP, 4) for k in range(first, last + 1)]
    if weight in weights.NEVER_LOWERED:
        grid = [f for f in grid if f >= 1.0]
    return grid


def _level_ref(weight: str, level: str) -> str:
    """Name of the ``$defs`` entry of ``weight`` at ``level`` (shared where the grid is)."""
    shared = factor_grid(level, weight) == factor_grid(level)
    return f"level_{level}" if shared else f"{weight}_{level}"


def answer_schema() -> dict[str, Any]:
    """JSON Schema of the answer, built from :mod:`services.common.weights` at call time.

    Sent to backends as Ollama's ``format`` / OpenAI's ``response_format``. The schema itself
    carries the rules, so that a decoder constrained by it cannot write an answer that
    :func:`parse_answer` refuses for its adjustments:

    * ``adjustments`` is an object with one property per weight (so one entry per weight),
      each ``null`` (unchanged) or one branch per level (``anyOf``): ``level`` a ``const``,
      ``factor`` an ``enum`` of that level's :func:`factor_grid`;
    * a weight that may never be lowered (``w_coll``) has only the branches of the levels
      whose factors are at least 1, and only those factors.

    It stays inside OpenAI's strict subset: every property required, ``additionalProperties:
    false`` everywhere, an object at the root, ``anyOf``/``const``/``enum``/``$ref`` only.
    :func:`parse_answer` also accepts the older list form ``[{weight, level, factor}, ...]``.
    """
    defs: dict[str, Any] = {}
    adjustment_props: dict[str, Any] = {}
    for weight in weights.BASE_WEIGHTS:
        branches: list[dict[str, Any]] = []
        for level in weights.LEVEL_RANGES:
            grid = factor_grid(level, weight)
            if not grid:
                continue
            name = _level_ref(weight, level)
            low, high = weights.LEVEL_RANGES[level]
            defs.setdefault(name, {
                "type": "object",
                "additionalProperties": False,
                "required": ["level", "factor"],
                "properties": {
                    "level": {"type": "string", "const": level},
                    "factor": {
                        "type": "number",
                        "enum": grid,
                        "description": f"multiplier of the base weight, level {level}: {low:g} to {high:g}",
                    },
                },
            })
            branches.append({"$ref": f"#/$defs/{name}"})
        adjustment_props[weight] = {"anyOf": [{"type": "null"}, *branches]}
    return {
        "type": "object",
        "additionalProperties": False,
        "required": list(_TOP_KEYS),
        "properties": {
            "style": {"type": "string", "enum": list(weights.STYLES)},
            "adjustments": {
                "type": "object",
                "description": "per weight: null keeps its base value, else a level and a factor of that level",
                "additionalProperties": False,
                "required": list(adjustment_props),
                "properties": adjustment_props,
            },
            "rationale": {"type": "string", "maxLength": MAX_RATIONALE_CHARS},
        },
        "$defs": defs,
    }


def schema_form(answer: dict[str, Any]) -> dict[str, Any]:
    """An answer in the list form (``Decision.to_dict``, the few-shot files) rewritten in the
    form :func:`answer_schema` describes (``adjustments`` keyed by weight, ``null`` if absent)."""
    by_weight = {a["weight"]: {"level": a["level"], "factor": a["factor"]} for a in answer["adjustments"]}
    return {
        "style": answer["style"],
        "adjustments": {w: by_weight.get(w) for w in weights.BASE_WEIGHTS},
        "rationale": answer["rationale"],
    }


# ----------------------------------------------------------------------------- extraction
def _object_spans(text: str) -> list[tuple[int, int]]:
    """Top-level balanced ``{...}`` spans, respecting JSON strings inside a span."""
    spans: list[tuple[int, int]] = []
    depth = 0
    start = -1
    in_string = False
    escaped = False
    for i, ch in enumerate(text):
        if depth == 0:
            if ch == "{":
                depth, start, in_string, escaped = 1, i, False, False
            continue
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
            continue
        if ch == '"':
            in_string = True
        elif ch == "{":
            depth += 1
        elif ch == "}":
            depth -= 1
            if depth == 0:
                spans.append((start, i + 1))
    return spans


class _JsonObject(dict):
    """A decoded JSON object that remembers the keys its text gave more than once (plain
    ``json.loads`` keeps the last and forgets the others)."""

    duplicates: tuple[str, ...] = ()

    @classmethod
    def of_pairs(cls, pairs: list[tuple[str, Any]]) -> _JsonObject:
        obj = cls(pairs)
        if len(obj) != len(pairs):
            seen: set[str] = set()
            obj.duplicates = tuple(k for k, _ in pairs if k in seen or seen.add(k))
        return obj


def _refuse_constant(name: str) -> float:
    raise ValueError(f"{name} is not valid JSON")


def _extract_object(text: str) -> dict[str, Any] | None:
    """The answer object in ``text`` (see module docstring), or ``None``."""
    found: list[dict[str, Any]] = []
    for start, end in _object_spans(text):
        try:
            value = json.loads(text[start:end], parse_constant=_refuse_constant,
                               object_pairs_hook=_JsonObject.of_pairs)
        except (ValueError, RecursionError):
            continue
        if isinstance(value, dict):
            if "style" in value:
                return value
            found.append(value)
    return found[0] if found else None


# ----------------------------------------------------------------------------- validation
def _one_line(message: str, limit: int = 200) -> str:
    line = " ".join(str(message).split())
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _classify(adjustments: list[Adjustment]) -> str:
    """Reason code of the first adjustment the weights contract refuses (same order)."""
    seen: set[str] = set()
    for adj in adjustments:
        if adj.weight not in weights.BASE_WEIGHTS:
            return "unknown_weight"
        if adj.weight in seen:
            return "duplicate_weight"
        seen.add(adj.weight)
        if adj.level not in weights.LEVEL_RANGES:
            return "schema"
        factor = float(adj.factor)
        low, high = weights.LEVEL_RANGES[adj.level]
        if not math.isfinite(factor) or not low <= factor <= high:
            return "out_of_range"
        if adj.weight in weights.NEVER_LOWERED and factor < 1.0:
            return "lowers_w_coll"
    return "invalid"


def _list_form(by_weight: dict[str, Any]) -> list[dict[str, Any]] | tuple[str, str]:
    """``{"w_coll": {"level", "factor"} | null, ...}`` as the list form, or (code, reason)."""
    duplicates = getattr(by_weight, "duplicates", ())
    if duplicates:
        return "duplicate_weight", f"adjustments name {duplicates[0]!r} twice"
    out: list[dict[str, Any]] = []
    for weight, value in by_weight.items():
        if value is None:
            continue
        if getattr(value, "duplicates", ()):
            return "schema", f"adjustments.{weight} gives {value.duplicates[0]!r} twice"
        if not isinstance(value, dict):
            return "schema", f"adjustments.{weight} must be null or an object, got {type(value).__name__}"
        keys = sorted(str(k) for k in value)
        if keys != ["factor", "level"]:
            return "schema", f"adjustments.{weight} must have exactly 'level' and 'factor', got {keys}"
        out.append({"weight": weight, **value})
    return out


def _validate(obj: dict[str, Any]) -> Decision | tuple[str, str]:
    if getattr(obj, "duplicates", ()):
        return "schema", f"key {obj.duplicates[0]!r} given twice"
    missing = [key for key in _TOP_KEYS if key not in obj]
    if missing:
        return "schema", f"missing key {missing[0]!r}"
    extra = sorted(str(key) for key in obj if key not in _TOP_KEYS)
    if extra:
        return "schema", f"unexpected key {extra[0]!r}"
    if isinstance(obj["adjustments"], dict):  # the schema's form, keyed by weight
        converted = _list_form(obj["adjustments"])
        if isinstance(converted, tuple):
            return converted
        obj = {**obj, "adjustments": converted}
    try:
        wire = msgspec.convert(obj, _AnswerWire)
    except msgspec.ValidationError as exc:
        return "schema", _one_line(str(exc))
    if wire.style not in weights.STYLES:
        return "schema", f"style {wire.style!r} not one of {', '.join(weights.STYLES)}"
    if len(wire.rationale) > MAX_RATIONALE_CHARS:
        return "schema", (
            f"rationale has {len(wire.rationale)} characters (max {MAX_RATIONALE_CHARS})"
        )
    for i, adj in enumerate(wire.adjustments):
        if adj.level not in weights.LEVEL_RANGES:
            return "schema", (
                f"adjustments[{i}].level {adj.level!r} not one of "
                f"{', '.join(weights.LEVEL_RANGES)}"
            )
    adjustments = [Adjustment(a.weight, a.level, float(a.factor)) for a in wire.adjustments]
    try:
        checked = weights.check_adjustments(adjustments)
        weights.apply(weights.BASE_WEIGHTS, checked)
    except WeightUpdateError as exc:
        return _classify(adjustments), _one_line(exc.reason)
    return Decision(style=wire.style, adjustments=checked, rationale=wire.rationale)


def parse_answer(text: str) -> Decision | Rejection:
    """Parse and validate one backend answer; never raises (see module docstring)."""
    try:
        if isinstance(text, (bytes, bytearray)):
            text = bytes(text).decode("utf-8", errors="replace")
        if not isinstance(text, str):
            return Rejection("schema", f"answer is {type(text).__name__}, not text")
        excerpt = _one_line(text, 80)
        if not text.strip():
            return Rejection("empty", "empty answer", excerpt)
        if len(text) > MAX_TEXT_CHARS:
            return Rejection(
                "too_long", f"answer has {len(text)} characters (max {MAX_TEXT_CHARS})", excerpt
            )
        obj = _extract_object(text)
        if obj is None:
            return Rejection("malformed_json", "no JSON object found in the answer", excerpt)
        result = _validate(obj)
        if isinstance(result, Decision):
            return result
        code, reason = result
        return Rejection(code, reason, excerpt)
    except Exception as exc:  # the gate must never take the caller down
        log.exception("parse_answer failed unexpectedly")
        return Rejection("invalid", _one_line(f"internal error: {type(exc).__name__}: {exc}"))
