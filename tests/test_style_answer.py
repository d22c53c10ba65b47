"""parse_answer: extraction, schema, the weights contract; property tests that it never raises."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.common import weights
from services.common.weights import Adjustment
from services.style.answer import (
    MAX_RATIONALE_CHARS,
    REJECTION_CODES,
    Decision,
    Rejection,
    answer_schema,
    factor_grid,
    parse_answer,
    schema_form,
)

GOOD: dict[str, Any] = {
    "style": "conservative",
    "adjustments": [
        {"weight": "w_coll", "level": "I", "factor": 2.0},
        {"weight": "w_speed", "level": "III", "factor": 0.5},
    ],
    "rationale": "dense traffic ahead",
}


def _with(**changes: Any) -> str:
    return json.dumps({**GOOD, **changes})


def _adj(**changes: Any) -> str:
    return _with(adjustments=[{"weight": "w_lon", "level": "I", "factor": 2.0, **changes}])


def test_accepts_a_valid_answer() -> None:
    decision = parse_answer(json.dumps(GOOD))
    assert decision == Decision(
        style="conservative",
        adjustments=[Adjustment("w_coll", "I", 2.0), Adjustment("w_speed", "III", 0.5)],
        rationale="dense traffic ahead",
    )
    assert decision.resolved_weights()["w_speed"] == pytest.approx(1.25)
    assert decision.to_dict() == GOOD


@pytest.mark.parametrize(
    "text",
    [
        "```json\n" + json.dumps(GOOD) + "\n```",
        "Sure! Here is my decision:\n" + json.dumps(GOOD, indent=2) + "\nDrive safely.",
        "Note {see below}. " + json.dumps(GOOD),  # a non-JSON brace span before the object
        '{"hint": 1} then ' + json.dumps(GOOD),  # an object without "style" is not preferred
        json.dumps({**GOOD, "rationale": "braces } and { in a string"}),
    ],
)
def test_extraction_tolerates_fences_and_prose(text: str) -> None:
    assert isinstance(parse_answer(text), Decision)


def test_integer_factor_is_accepted() -> None:
    decision = parse_answer(_adj(factor=2))
    assert isinstance(decision, Decision) and decision.adjustments[0].factor == 2.0


def test_empty_adjustments_means_base_weights() -> None:
    decision = parse_answer(_with(adjustments=[]))
    assert isinstance(decision, Decision)
    assert decision.resolved_weights() == weights.BASE_WEIGHTS


@pytest.mark.parametrize(
    ("text", "code", "in_reason"),
    [
        ("", "empty", "empty"),
        ("   \n", "empty", "empty"),
        ("x" * 70_000, "too_long", "characters"),
        ("I would drive carefully.", "malformed_json", "no JSON"),
        (json.dumps(GOOD)[:-5], "malformed_json", "no JSON"),  # truncated
        (json.dumps(GOOD).replace('"', "'"), "malformed_json", "no JSON"),
        (_adj(factor=float("nan")), "malformed_json", "no JSON"),  # NaN is not JSON
        ("[1, 2, 3]", "malformed_json", "no JSON"),
        (json.dumps({"adjustments": [], "rationale": ""}), "schema", "'style'"),
        (json.dumps({"style": "aggressive", "rationale": ""}), "schema", "'adjustments'"),
        (_with(extra=1), "schema", "'extra'"),
        (_with(style="sporty"), "schema", "sporty"),
        (_with(style=1), "schema", "$.style"),
        (_with(rationale="x" * (MAX_RATIONALE_CHARS + 1)), "schema", "rationale"),
        (_with(adjustments={"w_coll": 2.0}), "schema", "adjustments"),
        (_adj(level="IV"), "schema", "'IV'"),
        (_adj(factor="2.0"), "schema", "factor"),
        (_adj(factor=True), "schema", "factor"),
        (_adj(note="x"), "schema", "note"),
        (_with(adjustments=[{"weight": "w_lon", "level": "I"}]), "schema", "factor"),
        (_adj(weight="w_comfort"), "unknown_weight", "w_comfort"),
        (_adj(factor=3.5), "out_of_range", "outside"),
        (_adj(level="III", factor=1.2), "out_of_range", "outside"),
        # 1e400 overflows to inf when decoded
        (_adj(factor=2.0).replace("2.0", "1e400"), "out_of_range", "finite"),
        (_with(adjustments=[{"weight": "w_coll", "level": "III", "factor": 0.5}]),
         "lowers_w_coll", "lowered"),
        (_with(adjustments=[{"weight": "w_lon", "level": "I", "factor": 2.0},
                            {"weight": "w_lon", "level": "II", "factor": 1.2}]),
         "duplicate_weight", "twice"),
    ],
)
def test_rejections_carry_a_code_and_one_line_reason(text: str, code: str, in_reason: str) -> None:
    result = parse_answer(text)
    assert isinstance(result, Rejection), result
    assert result.code == code, result
    assert in_reason in result.reason
    assert "\n" not in result.reason and len(result.reason) <= 200


def test_non_text_input_is_rejected_not_raised() -> None:
    assert isinstance(parse_answer(None), Rejection)  # type: ignore[arg-type]
    assert isinstance(parse_answer(json.dumps(GOOD).encode()), Decision)  # type: ignore[arg-type]
    assert isinstance(parse_answer("[" * 100_00), Rejection)


def test_schema_is_built_from_the_weights_contract(monkeypatch: pytest.MonkeyPatch) -> None:
    schema = answer_schema()
    per_weight = schema["properties"]["adjustments"]["properties"]
    assert list(per_weight) == list(weights.BASE_WEIGHTS)
    assert schema["properties"]["style"]["enum"] == list(weights.STYLES)

    def levels(weight: str) -> dict[str, list[float]]:
        out = {}
        for branch in per_weight[weight]["anyOf"][1:]:
            level = schema["$defs"][branch["$ref"].rsplit("/", 1)[1]]["properties"]
            out[level["level"]["const"]] = level["factor"]["enum"]
        return out

    assert per_weight["w_dev"]["anyOf"][0] == {"type": "null"}
    assert levels("w_dev") == {"I": factor_grid("I"), "II": factor_grid("II"), "III": factor_grid("III")}
    assert levels("w_coll") == {"I": factor_grid("I"), "II": factor_grid("II")}  # never lowered
    assert factor_grid("II") == [1.0, 1.05, 1.1, 1.15, 1.2, 1.25, 1.3, 1.35, 1.4]
    monkeypatch.setitem(weights.LEVEL_RANGES, "I", (1.5, 4.0))
    schema = answer_schema()
    per_weight = schema["properties"]["adjustments"]["properties"]
    assert max(levels("w_lon")["I"]) == 4.0
    assert isinstance(parse_answer(_adj(factor=3.5)), Decision)  # validation reads it too


#: What OpenAI's strict mode accepts in a schema (its documented subset).
_STRICT_KEYWORDS = {
    "type", "properties", "required", "additionalProperties", "enum", "const", "anyOf", "$ref",
    "$defs", "items", "description", "maxLength", "minLength", "minItems", "maxItems",
    "minimum", "maximum", "pattern", "format",
}


def test_schema_stays_inside_openai_strict_mode() -> None:
    schema = answer_schema()
    assert schema["type"] == "object" and "anyOf" not in schema  # an object at the root

    def walk(node: Any, where: str) -> None:
        if isinstance(node, dict):
            if where.endswith("/properties") or where.endswith("/$defs"):
                for name, sub in node.items():
                    walk(sub, f"{where}/{name}")
                return
            assert set(node) <= _STRICT_KEYWORDS, (where, set(node) - _STRICT_KEYWORDS)
            if node.get("type") == "object":
                assert node["additionalProperties"] is False, where
                assert node["required"] == list(node["properties"]), where
            if "$ref" in node:
                assert node["$ref"].removeprefix("#/$defs/") in schema["$defs"], where
            for key, sub in node.items():
                walk(sub, f"{where}/{key}")
        elif isinstance(node, list):
            for i, sub in enumerate(node):
                walk(sub, f"{where}[{i}]")

    walk(schema, "#")
    enums = [len(d["properties"]["factor"]["enum"]) for d in schema["$defs"].values()]
    assert sum(enums) <= 500  # well inside strict mode's limits on enum values


@pytest.mark.parametrize(
    ("adjustments", "code"),
    [
        ({"w_coll": {"level": "I", "factor": 2.0}}, None),
        ({"w_coll": None, "w_lon": {"level": "III", "factor": 0.5}}, None),
        ({"w_coll": {"level": "III", "factor": 0.5}}, "lowers_w_coll"),
        ({"w_dev": {"level": "II", "factor": 1.55}}, "out_of_range"),
        ({"w_fun": {"level": "I", "factor": 2.0}}, "unknown_weight"),
        ({"w_dev": {"level": "I"}}, "schema"),
        ({"w_dev": 2.0}, "schema"),
    ],
)
def test_the_schemas_form_keyed_by_weight_is_parsed(adjustments: dict, code: str | None) -> None:
    result = parse_answer(_with(adjustments=adjustments))
    if code is None:
        assert isinstance(result, Decision)
        assert result.to_dict()["adjustments"] == [
            {"weight": w, **a} for w, a in adjustments.items() if a is not None
        ]
        assert parse_answer(json.dumps(schema_form(result.to_dict()))) == result
    else:
        assert isinstance(result, Rejection) and result.code == code, result


def test_a_key_given_twice_is_refused_not_silently_replaced() -> None:
    twice = _with(adjustments={"w_coll": {"level": "I", "factor": 2.0}}).replace(
        '"w_coll": {"level": "I", "factor": 2.0}',
        '"w_coll": {"level": "I", "factor": 2.0}, "w_coll": {"level": "I", "factor": 3.0}')
    assert parse_answer(twice).code == "duplicate_weight"
    assert parse_answer(json.dumps(GOOD)[:-1] + ', "style": "aggressive"}').code == "schema"


# ----------------------------------------------------------------------------- properties
def _assert_sound(result: Decision | Rejection) -> None:
    """A Decision is fully valid under the contract; a Rejection names a known code."""
    if isinstance(result, Decision):
        assert result.style in weights.STYLES
        assert isinstance(result.rationale, str) and len(result.rationale) <= MAX_RATIONALE_CHARS
        assert weights.check_adjustments(result.adjustments) == result.adjustments
        new = weights.apply(weights.BASE_WEIGHTS, result.adjustments)
        assert new["w_coll"] >= weights.BASE_WEIGHTS["w_coll"]
    else:
        assert isinstance(result, Rejection)
        assert result.code in REJECTION_CODES and result.reason and "\n" not in result.reason


PROPS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@PROPS
@given(st.text(max_size=400))
def test_arbitrary_text_never_raises(text: str) -> None:
    _assert_sound(parse_answer(text))


@PROPS
@given(st.text(alphabet='{}[]":,.0123456789eE-+ \\nulltruefalse', max_size=200))
def test_json_like_noise_never_raises(text: str) -> None:
    _assert_sound(parse_answer(text))


_json_scalars = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=12)
_factors = (
    st.floats(min_value=0.0, max_value=4.0)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.integers(-3, 5)
    | _json_scalars
)


def _mostly(good: st.SearchStrategy, bad: st.SearchStrategy) -> st.SearchStrategy:
    """``good`` nine times in ten (mutations stay rare, so later checks get reached)."""
    return st.integers(0, 9).flatmap(lambda i: good if i else bad)


_adjustment = st.fixed_dictionaries(
    {
        "weight": _mostly(st.sampled_from(list(weights.BASE_WEIGHTS)),
                          st.sampled_from(["w_comfort", "W_COLL", ""]) | _json_scalars),
        "level": _mostly(st.sampled_from(list(weights.LEVEL_RANGES)),
                         st.sampled_from(["IV", "i"]) | _json_scalars),
        "factor": _mostly(st.floats(min_value=0.0, max_value=4.0), _factors),
    }
).flatmap(
    lambda adj: _mostly(st.just(adj), _json_scalars.map(lambda x: {**adj, "note": x}))
)
_answer = st.fixed_dictionaries(
    {
        "style": _mostly(st.sampled_from(list(weights.STYLES)),
                         st.sampled_from(["sporty", ""]) | _json_scalars),
        "adjustments": _mostly(
            st.lists(_adjustment, max_size=4), st.lists(_adjustment, max_size=8) | _json_scalars
        ),
        "rationale": _mostly(st.text(max_size=20),
                             st.just("x" * (MAX_RATIONALE_CHARS + 1)) | _json_scalars),
    }
).flatmap(
    lambda obj: _mostly(st.just(obj), _json_scalars.map(lambda x: {**obj, "extra": x}))
)


def _expected_valid(obj: Any) -> bool:
    """Independent oracle: is this answer object valid?"""
    if not isinstance(obj, dict) or set(obj) != {"style", "adjustments", "rationale"}:
        return False
    if obj["style"] not in weights.STYLES or not isinstance(obj["rationale"], str):
        return False
    if len(obj["rationale"]) > MAX_RATIONALE_CHARS or not isinstance(obj["adjustments"], list):
        return False
    adjustments = []
    for adj in obj["adjustments"]:
        if set(adj) != {"weight", "level", "factor"}:
            return False
        factor = adj["factor"]
        if not isinstance(adj["weight"], str) or not isinstance(adj["level"], str):
            return False
        if isinstance(factor, bool) or not isinstance(factor, (int, float)):
            return False
        adjustments.append(Adjustment(adj["weight"], adj["level"], float(factor)))
    try:
        weights.apply(weights.BASE_WEIGHTS, adjustments)
    except weights.WeightUpdateError:
        return False
    return True


def _has_non_finite(value: Any) -> bool:
    """json.dumps writes NaN/Infinity for these, which is not JSON."""
    if isinstance(value, float):
        return not math.isfinite(value)
    if isinstance(value, dict):
        return any(_has_non_finite(v) for v in value.values())
    if isinstance(value, list):
        return any(_has_non_finite(v) for v in value)
    return False


def _wrap(text: str, how: int) -> str:
    return [text, f"```json\n{text}\n```", f"My answer:\n{text}\nThanks.", text[: len(text) // 2]][how]


@PROPS
@given(_answer, st.integers(0, 3))
def test_mutated_answers_accepted_exactly_when_valid(obj: dict[str, Any], how: int) -> None:
    text = _wrap(json.dumps(obj), how)  # how == 3 truncates: never valid
    result = parse_answer(text)
    _assert_sound(result)
    valid = how != 3 and not _has_non_finite(obj) and _expected_valid(obj)
    assert isinstance(result, Decision) == valid, (result, obj)
    if valid:
        assert result.to_dict()["style"] == obj["style"]
        assert [a.weight for a in result.adjustments] == [a["weight"] for a in obj["adjustments"]]


@PROPS
@given(
    st.lists(
        st.tuples(
            st.sampled_from(list(weights.BASE_WEIGHTS)),
            st.sampled_from(list(weights.LEVEL_RANGES)),
            st.floats(min_value=0.05, max_value=3.5),
        ),
        max_size=7,
    )
)
def test_in_range_answers_match_the_contract(items: list[tuple[str, str, float]]) -> None:
    """For well-formed answers, acceptance agrees exactly with weights.apply."""
    adjustments = [Adjustment(w, level, f) for w, level, f in items]
    text = json.dumps({"style": "aggressive", "rationale": "r",
                       "adjustments": [{"weight": w, "level": l, "factor": f} for w, l, f in items]})
    result = parse_answer(text)
    try:
        expected = weights.apply(weights.BASE_WEIGHTS, adjustments)
    except weights.WeightUpdateError:
        assert isinstance(result, Rejection)
        assert result.code in {"unknown_weight", "duplicate_weight", "out_of_range", "lowers_w_coll"}
    else:
        assert isinstance(result, Decision) and result.resolved_weights() == expected
