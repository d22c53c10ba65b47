"""Fuzzing the style VLM's answers: ``parse_answer`` gets >= 10,000 random and mutated answers;
it never raises, every Decision passes :func:`weights.apply` and never lowers ``w_coll``; an
independent oracle says which structured answers must be accepted and with which code the rest
are refused.

Seeded RNGs (reproducible, no hypothesis shrinking time): every run feeds the same inputs.
The test asserts its counts and prints them (``pytest -s`` shows them); the helpers shared
by the fuzz tests are in ``tests/fuzzing.py``.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import random
from typing import Any

import pytest

from services.common import weights as W
from services.style.answer import (
    MAX_RATIONALE_CHARS,
    MAX_TEXT_CHARS,
    REJECTION_CODES,
    Decision,
    Rejection,
    parse_answer,
)
from tests.fuzzing import (
    BAD_LEVELS,
    BAD_STYLES,
    BAD_TYPED_WEIGHTS,
    LEVELS,
    UNKNOWN_WEIGHTS,
    check_weights_in_force,
    random_adjustments,
    random_factor,
    random_text,
    report,
)


pytestmark = pytest.mark.slow  # fuzzing: tens of thousands of inputs, real zenoh sessions


# =============================================================================== answers


def valid_answer(rng: random.Random) -> dict[str, Any]:
    rationale_len = rng.choice([0, 1, 20, 80, MAX_RATIONALE_CHARS])
    return {
        "style": rng.choice(W.STYLES),
        "adjustments": random_adjustments(rng),
        "rationale": random_text(rng, rationale_len).replace("\x00", " "),
    }


def oracle(obj: Any) -> bool:
    """Independent statement of the answer contract (docs/design/style.md, "The answer contract")."""
    if not isinstance(obj, dict) or set(obj) != {"style", "adjustments", "rationale"}:
        return False
    if not isinstance(obj["style"], str) or obj["style"] not in W.STYLES:
        return False
    if not isinstance(obj["rationale"], str) or len(obj["rationale"]) > MAX_RATIONALE_CHARS:
        return False
    adjustments = obj["adjustments"]
    if not isinstance(adjustments, list):
        return False
    seen = set()
    for adj in adjustments:
        if not isinstance(adj, dict) or set(adj) != {"weight", "level", "factor"}:
            return False
        weight, level, factor = adj["weight"], adj["level"], adj["factor"]
        if not isinstance(weight, str) or weight not in W.BASE_WEIGHTS or weight in seen:
            return False
        seen.add(weight)
        if not isinstance(level, str) or level not in W.LEVEL_RANGES:
            return False
        if isinstance(factor, bool) or not isinstance(factor, (int, float)):
            return False
        low, high = W.LEVEL_RANGES[level]
        if not (math.isfinite(factor) and low <= factor <= high):
            return False
        if weight in W.NEVER_LOWERED and factor < 1.0:
            return False
    return True


#: Raw JSON text substituted for a placeholder factor: (literal, acceptable codes).
RAW_FACTORS: list[tuple[str, set[str]]] = [
    ("NaN", {"malformed_json"}), ("Infinity", {"malformed_json"}),
    ("-Infinity", {"malformed_json"}), ("1e400", {"out_of_range"}),
    ("-1e400", {"out_of_range"}), ("1" + "0" * 400, {"schema"}),
    ("1" + "0" * 5000, {"malformed_json", "schema"}),  # past Python's int digit limit
    ("2.0000000000000000000001", {"out_of_range", "schema"}),  # level-dependent, see below
]

BAD_FACTORS: list[Any] = [
    -1.0, 0.0, -0.0, 1e308, -1e308, 1e-308, 10**30, 2**64, 2**63 - 1, -(2**63), 3.0000001,
    0.0999999, 100, "2.0", "", True, False, None, [2.0], {"v": 2.0},
]


def mutate_answer(rng: random.Random, obj: dict[str, Any]) -> tuple[dict[str, Any] | str, set[str] | None, str]:
    """One single-defect mutation of a valid answer: (object or raw text, codes, name).

    ``codes``: the rejection codes the defect must produce (``None``: the oracle decides).
    """
    obj = json.loads(json.dumps(obj))
    adjs = obj["adjustments"]
    kind = rng.randrange(17)
    if kind == 0:
        del obj[rng.choice(list(obj))]
        return obj, {"schema"}, "missing_key"
    if kind == 1:
        obj[rng.choice(["extra", "confidence", "Style", "weights", ""])] = rng.choice([1, "x", None, []])
        return obj, {"schema"}, "extra_key"
    if kind == 2:
        obj["style"] = rng.choice(BAD_STYLES)
        return obj, {"schema"}, "bad_style"
    if kind == 3:
        obj["rationale"] = rng.choice([
            "x" * (MAX_RATIONALE_CHARS + rng.randint(1, 5000)), None, 5, ["why"], {"r": 1}, False])
        return obj, {"schema"}, "bad_rationale"
    if kind == 4:
        obj["adjustments"] = rng.choice([None, "w_coll", 3, {"weight": "w_coll"}, True])
        return obj, {"schema"}, "adjustments_not_list"
    if not adjs:
        obj["adjustments"] = adjs = random_adjustments(rng, rng.randint(1, 3))
    i = rng.randrange(len(adjs))
    if kind == 5:
        adjs[i] = rng.choice([None, "w_coll", 2.0, ["w_coll", "I", 2.0], []])
        return obj, {"schema"}, "adjustment_not_object"
    if kind == 6:
        if rng.random() < 0.5:
            del adjs[i][rng.choice(["weight", "level", "factor"])]
        else:
            adjs[i][rng.choice(["note", "Factor", "value"])] = 1
        return obj, {"schema"}, "adjustment_keys"
    if kind == 7:
        adjs[i]["weight"] = rng.choice(UNKNOWN_WEIGHTS)
        return obj, {"unknown_weight"}, "unknown_weight"
    if kind == 8:
        adjs[i]["weight"] = rng.choice(BAD_TYPED_WEIGHTS)
        return obj, {"schema"}, "weight_not_string"
    if kind == 9:
        dup = dict(adjs[i])
        if rng.random() < 0.5:  # the copy may carry another, still valid, level/factor
            dup["level"] = rng.choice(("I", "II") if dup["weight"] in W.NEVER_LOWERED else LEVELS)
            dup["factor"] = random_factor(rng, dup["level"])
        adjs.insert(rng.randint(i + 1, len(adjs)), dup)
        return obj, {"duplicate_weight"}, "duplicate_weight"
    if kind == 10:
        adjs[i]["level"] = rng.choice(BAD_LEVELS)
        return obj, {"schema"}, "bad_level"
    if kind == 11:
        factor = rng.choice(BAD_FACTORS)
        adjs[i]["factor"] = factor
        if isinstance(factor, bool) or not isinstance(factor, (int, float)):
            return obj, {"schema"}, "factor_not_number"
        return obj, None, "factor_value"  # out of range, or accidentally inside: oracle decides
    if kind == 12:  # a factor from another level's range
        level = adjs[i]["level"]
        other = rng.choice([lv for lv in LEVELS if lv != level])
        low, high = W.LEVEL_RANGES[other]
        adjs[i]["factor"] = rng.uniform(low, high)
        return obj, None, "factor_other_level"
    if kind == 13:  # just outside the range
        low, high = W.LEVEL_RANGES[adjs[i]["level"]]
        adjs[i]["factor"] = rng.choice([low - 1e-9, high + 1e-9, low - 0.05, high * 1.01])
        return obj, None, "factor_edge"
    if kind == 14:  # lower w_coll
        obj["adjustments"] = [a for a in adjs if a["weight"] != "w_coll"]
        obj["adjustments"].insert(0, {"weight": "w_coll", "level": "III",
                                      "factor": random_factor(rng, "III")})
        return obj, {"lowers_w_coll"}, "lowers_w_coll"
    if kind == 15:  # more entries than weights: some weight twice
        obj["adjustments"] = adjs + random_adjustments(rng, len(W.WEIGHT_NAMES))
        return obj, {"duplicate_weight"}, "too_many"
    # kind 16: a non-JSON or huge number literal as text
    literal, codes = rng.choice(RAW_FACTORS)
    adjs[i]["factor"] = "__FACTOR__"
    text = json.dumps(obj).replace('"__FACTOR__"', literal)
    if literal.startswith("2.0000"):  # 2.0: inside level I only
        codes = set() if adjs[i]["level"] == "I" else {"out_of_range"}
    return text, codes, f"raw_{literal[:8]}"


def wrap(rng: random.Random, text: str) -> str:
    """Surround a JSON answer the way chat models do (no braces in the prose)."""
    pick = rng.randrange(5)
    if pick == 0:
        return text
    if pick == 1:
        return "```json\n" + text + "\n```"
    if pick == 2:
        return "Here is my decision:\n" + text + "\nDrive safely."
    if pick == 3:
        return "```\n" + text + "\n```\n"
    return "\n\n  " + text + "  \n"


def text_mutation(rng: random.Random, text: str) -> Any:
    pick = rng.randrange(10)
    if pick == 0:
        return text[: rng.randrange(len(text))]  # truncated
    if pick == 1:
        chars = list(text)
        for _ in range(rng.randint(1, 5)):
            chars[rng.randrange(len(chars))] = rng.choice('{}[]":,\\0x \n')
        return "".join(chars)
    if pick == 2:  # duplicate key: the last one wins in JSON, the gate still validates it
        return text.replace('"style": ', f'"style": "{rng.choice(W.STYLES)}", "style": ', 1)
    if pick == 3:
        return "```json\n" + text  # unterminated fence
    if pick == 4:
        return '{"style": "aggressive"} ' + text  # an earlier object with "style" wins
    if pick == 5:
        return text.encode()  # bytes
    if pick == 6:
        return "x" * (MAX_TEXT_CHARS - len(text) + rng.randint(1, 10)) + text  # too long
    if pick == 7:
        depth = rng.choice([50, 5_000, 30_000])
        return '{"style": ' + "[" * depth + "]" * depth + "}"  # deep nesting
    if pick == 8:
        return text.replace("{", "{\n//comment\n", 1)  # JSON5, not JSON
    return rng.choice([None, 42, 3.5, ["a"], {"style": "aggressive"}, b"\xff\xfe", ""])


def random_json(rng: random.Random, depth: int = 0) -> Any:
    pick = rng.randrange(9 if depth < 4 else 6)
    if pick == 0:
        return None
    if pick == 1:
        return rng.choice([True, False])
    if pick == 2:
        return rng.randint(-(10**20), 10**20)
    if pick == 3:
        return rng.uniform(-1e6, 1e6)
    if pick == 4:
        return random_text(rng, rng.randint(0, 12))
    if pick == 5:
        return rng.choice(["style", "aggressive", "w_coll", "I", "adjustments"])
    if pick == 6:
        return [random_json(rng, depth + 1) for _ in range(rng.randint(0, 4))]
    keys = ["style", "adjustments", "rationale", "weight", "level", "factor", "x"]
    return {rng.choice(keys): random_json(rng, depth + 1) for _ in range(rng.randint(0, 5))}


def check_answer_result(result: Any) -> str:
    """The invariants of every parse_answer result; returns "accepted" or the code."""
    assert isinstance(result, (Decision, Rejection)), result
    if isinstance(result, Rejection):
        assert result.code in REJECTION_CODES, result
        assert isinstance(result.reason, str) and "\n" not in result.reason
        assert not result.reason.startswith("internal error"), result
        return result.code
    assert result.style in W.STYLES
    assert isinstance(result.rationale, str) and len(result.rationale) <= MAX_RATIONALE_CHARS
    resolved = W.apply(W.BASE_WEIGHTS, result.adjustments)  # raises if the gate let one through
    check_weights_in_force(resolved)
    assert resolved == result.resolved_weights()
    for adj in result.adjustments:
        low, high = W.LEVEL_RANGES[adj.level]
        assert type(adj.factor) is float and low <= adj.factor <= high
    return "accepted"


def test_fuzz_parse_answer(caplog: pytest.LogCaptureFixture) -> None:
    rng = random.Random(20240601)
    caplog.set_level(logging.ERROR, logger="services.style.answer")
    by_code: collections.Counter[str] = collections.Counter()
    by_category: collections.Counter[str] = collections.Counter()
    mutations: collections.Counter[str] = collections.Counter()
    oracle_checked = 0

    def run(category: str, text: Any, expect: bool | None = None,
            codes: set[str] | None = None) -> None:
        nonlocal oracle_checked
        outcome = check_answer_result(parse_answer(text))
        by_code[outcome] += 1
        by_category[category] += 1
        if expect is not None:
            oracle_checked += 1
            assert (outcome == "accepted") == expect, (category, outcome, text)
        if codes is not None and outcome != "accepted":
            assert outcome in codes, (category, outcome, codes, text)

    for _ in range(1500):  # random text of every kind
        run("random_text", random_text(rng, rng.choice([0, 1, 5, 40, 300, 3000])))
    for _ in range(1500):  # random JSON values and JSON-like objects
        value = random_json(rng)
        # Only a top-level object is the answer as a whole; braces inside a list or a string
        # may still hold an answer object that extraction finds (no verdict for those).
        run("random_json", json.dumps(value), expect=oracle(value) if isinstance(value, dict) else None)
    for _ in range(2000):  # valid answers in the wrappers chat models use
        obj = valid_answer(rng)
        assert oracle(obj)
        run("valid", wrap(rng, json.dumps(obj, indent=rng.choice([None, 2]))), expect=True)
    for _ in range(4000):  # single-defect mutations with the expected verdict and code
        obj, codes, name = mutate_answer(rng, valid_answer(rng))
        mutations[name] += 1
        if isinstance(obj, str):
            run("mutated_raw", wrap(rng, obj), expect=not codes if codes is not None else None,
                codes=codes or None)
        else:
            expect = oracle(obj)
            if codes is not None:
                assert not expect, (name, obj)  # the mutation did make it invalid
            run("mutated", wrap(rng, json.dumps(obj)), expect=expect, codes=codes)
    for _ in range(1600):  # text-level damage: truncation, flips, bytes, nesting, size
        run("text_mutation", text_mutation(rng, json.dumps(valid_answer(rng))))

    total = sum(by_category.values())
    internal_errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    report(f"parse_answer fuzz: {total} answers, by outcome", dict(by_code))
    report("by category", dict(by_category))
    report("single-defect mutations", dict(mutations))
    print(f"  oracle-checked verdicts: {oracle_checked}; internal errors: {len(internal_errors)}")
    assert total >= 10_000
    assert not internal_errors  # 0 exceptions inside parse_answer
    assert by_code["accepted"] >= 2000 and oracle_checked >= 6000
    for code in ("schema", "unknown_weight", "duplicate_weight", "out_of_range", "lowers_w_coll",
                 "malformed_json", "too_long", "empty"):
        assert by_code[code] > 0, code  # every refusal path was exercised
