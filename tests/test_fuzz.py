"""Fuzzing the three gates: VLM answers, bus messages, the planner's style gate.

Seeded RNGs (reproducible, no hypothesis shrinking time): every run feeds the same inputs.
Each test asserts its counts and prints them (``pytest -s tests/test_fuzz.py`` shows them):

* ``parse_answer``: >= 10,000 random and mutated answers; never raises, every Decision
  passes :func:`weights.apply` and never lowers ``w_coll``; an independent oracle says
  which structured answers must be accepted and with which code the rest are refused.
* the bus: >= 10,000 malformed payloads into every message type, over two real zenoh
  sessions on loopback; nothing escapes, every drop is counted by kind, the valid messages
  interleaved with the garbage all arrive, in order.
* :class:`StyleGate`: >= 10,000 WeightUpdate-like inputs, many built past
  ``__post_init__``; after every call the weights in force are valid.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import random
import string
import threading
import time
import types
from collections.abc import Callable, Iterator
from decimal import Decimal
from typing import Any

import msgspec
import numpy as np
import pytest

from services.common import bus as busmod
from services.common import weights as W
from services.common.bus import Bus
from services.common.contract import SCHEMA_VERSION
from services.common.contract.scene import AgentState, Control, EgoState, EpisodeSummary, LaneGeometry, SceneState
from services.common.weights import Adjustment
from services.common.contract.camera import MAX_IMAGE_BYTES, CameraFrame
from services.common.contract.plan import PlanMessage, WeightsInForce
from services.common.contract.style import StyleDecision, StyleStatus, WeightUpdate
from services.planner.style_gate import StyleGate
from services.style.answer import (
    MAX_RATIONALE_CHARS,
    MAX_TEXT_CHARS,
    REJECTION_CODES,
    Decision,
    Rejection,
    parse_answer,
)
from services.common.keyexprs import PLANNER_PLAN
from tests.conftest import bus_pair, free_endpoint, jpeg_claiming, tiny_jpeg, wait_until

pytestmark = pytest.mark.slow  # fuzzing: tens of thousands of inputs, real zenoh sessions

VEHICLE = "fuzz"
LEVELS = tuple(W.LEVEL_RANGES)


def report(title: str, counts: dict[str, int]) -> None:
    width = max(len(k) for k in counts)
    print(f"\n{title}")
    for key, value in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])):
        print(f"  {key:<{width}}  {value:>6}")


def ratio_is_a_level(weight: str, value: float, base: float) -> bool:
    """``value / base`` is 1 (absent) or inside one level's range (float tolerance)."""
    r = value / base
    if math.isclose(r, 1.0, rel_tol=1e-12):
        return True
    return any(low - 1e-12 <= r <= high + 1e-12 for low, high in W.LEVEL_RANGES.values())


def check_weights_in_force(weights: dict[str, float]) -> None:
    """The invariant of every weights dict the planner may score with."""
    assert set(weights) == set(W.WEIGHT_NAMES), weights
    for name, value in weights.items():
        assert type(value) is float and math.isfinite(value), (name, value)
        assert ratio_is_a_level(name, value, W.BASE_WEIGHTS[name]), (name, value)
    for name in W.NEVER_LOWERED:
        assert weights[name] >= W.BASE_WEIGHTS[name], weights


# =============================================================================== answers
def random_factor(rng: random.Random, level: str) -> float:
    low, high = W.LEVEL_RANGES[level]
    pick = rng.random()
    if pick < 0.1:
        return low
    if pick < 0.2:
        return high
    if pick < 0.3:
        return int(low) if float(int(low)) == low else round(rng.uniform(low, high), 1)
    return rng.uniform(low, high)


def random_adjustments(rng: random.Random, n: int | None = None) -> list[dict[str, Any]]:
    names = rng.sample(W.WEIGHT_NAMES, rng.randint(0, len(W.WEIGHT_NAMES)) if n is None else n)
    out = []
    for name in names:
        level = rng.choice(("I", "II") if name in W.NEVER_LOWERED else LEVELS)
        out.append({"weight": name, "level": level, "factor": random_factor(rng, level)})
    return out


ALPHABETS = (
    string.printable, string.ascii_letters + " ", '{}[]":,0123456789.eE-+ \n',
    "".join(map(chr, range(0x20, 0x2500))),
)


def random_text(rng: random.Random, n: int) -> str:
    return "".join(rng.choices(rng.choice(ALPHABETS), k=n))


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
UNKNOWN_WEIGHTS = ["w_comfort", "W_COLL", "w_coll ", " w_dis", "", "w_jerk", "speed", "w_", "wcoll",
                   "w_ｃoll", "w_coll\x00"]
BAD_TYPED_WEIGHTS: list[Any] = [None, 3, 1.5, True, ["w_coll"], {"w": 1}]
BAD_LEVELS: list[Any] = ["IV", "i", "", "I ", "1", "II.", "iii", None, 1, 2.0, ["I"], True]
BAD_STYLES: list[Any] = ["", "Aggressive", "sporty", "conservative ", "CONSERVATIVE", None, 1,
                         ["aggressive"], {"style": "aggressive"}, True]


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


# ============================================================================ style gate
def _valid_update(rng: random.Random, seq: int) -> WeightUpdate:
    adjs = [Adjustment(a["weight"], a["level"], float(a["factor"])) for a in random_adjustments(rng)]
    return WeightUpdate(seq=seq, sim_time_s=seq * 5.0, style=rng.choice(W.STYLES),
                        adjustments=adjs, source="fuzz")


BAD_GATE_FACTORS: list[Any] = [
    math.nan, math.inf, -math.inf, -1.0, 0.0, 1e308, 10**400, -(10**400), 2**64, "2.0", None, True,
    complex(2, 0), Decimal("2.0"), np.float64("nan"), np.float64(np.inf), np.float32(2.0),
    np.int64(2), [2.0], 3.5, 0.05, 0.95, 1.45,
]


def _bad_adjustment(rng: random.Random) -> Any:
    pick = rng.randrange(6)
    name, level = rng.choice(W.WEIGHT_NAMES), rng.choice(LEVELS)
    if pick == 0:
        return Adjustment(name, level, rng.choice(BAD_GATE_FACTORS))
    if pick == 1:
        return Adjustment(rng.choice(UNKNOWN_WEIGHTS + BAD_TYPED_WEIGHTS), level, 2.0)
    if pick == 2:
        return Adjustment(name, rng.choice(BAD_LEVELS), 1.2)
    if pick == 3:
        return Adjustment("w_coll", "III", random_factor(rng, "III"))
    if pick == 4:
        return rng.choice([None, {"weight": name, "level": level, "factor": 2.0}, (name, level, 2.0),
                           "w_coll", 3])
    return types.SimpleNamespace(weight=name, level=level, factor=2.0)  # duck-typed


def _bad_update(rng: random.Random, seq: int) -> tuple[Any, str]:
    """An update the gate must refuse, and how it was built."""
    base = _valid_update(rng, seq)
    pick = rng.randrange(6)
    if pick == 0:  # passes __post_init__ (finite factors), fails the weights contract
        adjs = list(base.adjustments) + [rng.choice([
            Adjustment("w_dis", "I", rng.choice([0.5, 1.2, 3.5, 100.0, -2.0])),
            Adjustment("w_unknown", "I", 2.0), Adjustment("w_coll", "III", 0.5),
            Adjustment("w_lat", "IV", 2.0), Adjustment(base.adjustments[0].weight, "II", 1.2)
            if base.adjustments else Adjustment("w_coll", "I", 0.5),
        ])]
        return msgspec.structs.replace(base, adjustments=adjs), "constructed"
    if pick == 1:  # decoded from builtins (msgspec.convert runs __post_init__ too)
        raw = msgspec.to_builtins(base)
        raw["adjustments"].append({"weight": rng.choice(W.WEIGHT_NAMES), "level": "I",
                                   "factor": rng.choice([0.2, 3.01, 1e9])})
        return msgspec.convert(raw, WeightUpdate), "converted"
    if pick == 2:  # bad adjustments forced in past __post_init__
        adjs = list(base.adjustments)
        adjs.insert(rng.randint(0, len(adjs)), _bad_adjustment(rng))
        msgspec.structs.force_setattr(base, "adjustments", adjs)
        return base, "forced_adjustment"
    if pick == 3:  # adjustments that are not a list of adjustments at all
        msgspec.structs.force_setattr(base, "adjustments", rng.choice([
            None, 5, "w_coll", {"w_coll": 2.0}, b"x", (a for a in [Adjustment("w_coll", "III", 0.5)]),
            [[Adjustment("w_coll", "I", 2.0)]],
        ]))
        return base, "forced_container"
    if pick == 4:  # a style that is not one
        msgspec.structs.force_setattr(base, "style", rng.choice(BAD_STYLES))
        return base, "forced_style"
    return rng.choice([  # duck-typed look-alikes, some missing attributes
        types.SimpleNamespace(seq=seq, style="aggressive"),
        types.SimpleNamespace(seq=seq, adjustments=[]),
        types.SimpleNamespace(seq="x", style="aggressive", adjustments=[_bad_adjustment(rng)]),
        types.SimpleNamespace(seq=None, style=None, adjustments=None),
        None, 42, "update",
    ]), "duck"


def test_fuzz_style_gate(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.ERROR, logger="services.planner.style_gate")
    rng = random.Random(777)
    gate = StyleGate(ttl_s=15.0)
    built: collections.Counter[str] = collections.Counter()
    n_calls = n_accepted = n_rejected = 0
    now = 0.0
    for seq in range(10_500):
        before = dict(gate.weights)
        if rng.random() < 0.35:
            update, how, valid = _valid_update(rng, seq), "valid", True
        else:
            (update, how), valid = _bad_update(rng, seq), False
        built[how] += 1
        now += rng.choice([0.1, 1.0, 5.0, 20.0]) if rng.random() < 0.9 else -30.0
        reason = gate.apply(update, now)  # must never raise
        n_calls += 1
        check_weights_in_force(gate.weights)
        if valid:
            assert reason is None, (reason, update)
            assert gate.weights == W.apply(W.BASE_WEIGHTS, update.adjustments)
            assert gate.style == update.style and gate.seq == update.seq
            n_accepted += 1
        else:
            assert isinstance(reason, str) and reason, update
            assert gate.weights == before  # nothing half-applied
            n_rejected += 1
        if rng.random() < 0.2:
            gate.tick(now + rng.choice([0.0, 10.0, 16.0, -1.0]))
            check_weights_in_force(gate.weights)
    report(f"StyleGate fuzz: {n_calls} updates ({n_accepted} accepted, {n_rejected} rejected), "
           "by construction", dict(built))
    reasons = collections.Counter()
    for reason, count in gate.rejected.items():
        reasons[reason.split(":")[0][:40]] += count
    report("rejections by reason", dict(reasons.most_common(15)))
    assert n_calls >= 10_000
    assert n_accepted == built["valid"] and n_rejected == n_calls - n_accepted
    assert gate.accepted == n_accepted and sum(gate.rejected.values()) == n_rejected
    assert all(built[k] > 500 for k in ("constructed", "converted", "forced_adjustment",
                                        "forced_container", "forced_style", "duck"))


# ================================================================================== bus
@pytest.fixture
def pair() -> Iterator[tuple[Bus, Bus]]:
    with bus_pair(free_endpoint(), VEHICLE) as buses:
        yield buses


JPEG = tiny_jpeg()
ADJ = [Adjustment("w_lon", "III", 0.5), Adjustment("w_coll", "I", 2.0)]
MARK = 7_000_000  # marker values of the valid messages (no mutation produces them)


def scene(mark: int) -> SceneState:
    return SceneState(
        scenario="highway-v0", seed=7, episode_id="test", step=mark, sim_time_s=0.3, dt_s=0.1,
        ego=EgoState(x_m=1.0, y_m=4.0, heading_rad=0.01, speed_mps=25.0, accel_mps2=0.5,
                     yaw_rate_radps=0.01, steering_rad=0.02),
        agents=[AgentState(id=2, x_m=30.0, y_m=4.0, heading_rad=0.0, speed_mps=22.0,
                           vx_mps=22.0, vy_mps=0.5)],
        lanes=[LaneGeometry.from_points(id="0>1#1", points=[(0.0, 4.0), (100.0, 4.0)],
                            width_m=4.0, speed_limit_mps=30.0)],
        ego_lane=0, target_x_m=200.0, target_y_m=4.0, speed_min_mps=20.0, speed_max_mps=30.0,
        lane_index=1, lane_count=3,
    )


#: For each message type: its registry topic, the subscriber kind its consumers declare, a
#: factory of valid messages carrying ``mark``, and the field holding the mark.
TYPES: dict[type[msgspec.Struct], tuple[str, str, Callable[[int], msgspec.Struct], str]] = {
    SceneState: ("sim/scene", "latest", scene, "step"),  # planner, style: Latest
    Control: ("planner/control", "queue",  # sim: Queue
              lambda m: Control(step=m, accel_mps2=-1.5, steering_rad=0.02), "step"),
    PlanMessage: ("planner/plan", "callback", lambda m: PlanMessage(  # launcher, viz
        step=m, sim_time_s=0.3, candidates=[[(2.5, 0.0), (5.0, 0.1)], [(2.0, 0.0), (4.0, -0.2)]],
        costs={"c_coll": [0.0, 1.0], "C_total": [1.2, 6.3]}, selected=0,
        weights=W.base_weights(), style="conservative", cycle_latency_ms=41.5, planner="fts",
        dt_s=0.5), "step"),
    CameraFrame: ("sim/camera", "latest", lambda m: CameraFrame(  # style: Latest
        step=m, sim_time_s=0.3, jpeg=JPEG, width=16, height=12), "step"),
    WeightUpdate: ("style/weights", "queue", lambda m: WeightUpdate(  # planner: Queue
        seq=m, sim_time_s=20.0, style="conservative", adjustments=ADJ, source="style/mock"),
        "seq"),
    StyleDecision: ("style/decision", "callback", lambda m: StyleDecision(
        seq=m, sim_time_s=20.0, style="conservative", adjustments=ADJ, rationale="dense",
        backend="mock", model="mock-1", prompt_hash="ab12", latency_s=0.8,
        raw_answer='{"style": "conservative"}', question="how?", accepted=True), "seq"),
    EpisodeSummary: ("sim/episode", "callback", lambda m: EpisodeSummary(
        scenario="highway-v0", seed=m, steps=300, sim_time_s=30.0, crashed=False,
        offroad=False, deadline_misses=2, reason="time_limit"), "seed"),
    StyleStatus: ("style/status", "callback", lambda m: StyleStatus(
        sim_time_s=5.0, ticks=m, requests=3, skipped=1, abandoned=0, accepted=2, rejected=1,
        rejections={"schema": 1}, backend="mock://"), "ticks"),
    WeightsInForce: ("planner/weights", "queue", lambda m: WeightsInForce(
        weights=W.base_weights(), style="conservative", seq=m, age_s=1.5), "seq"),
}

#: Fields whose negative value is invalid by contract (counts, indices).
NEGATIVE_INVALID: dict[type, tuple[str, ...]] = {
    EpisodeSummary: ("steps", "deadline_misses"),
    StyleStatus: ("ticks", "requests", "skipped", "abandoned", "accepted", "rejected"),
    PlanMessage: ("selected",),
    SceneState: ("lane_count", "lane_index"),
}


def builtins(msg: msgspec.Struct) -> dict[str, Any]:
    """``msg`` as msgpack-ready data: dicts, lists (tuples too), bytes kept as bytes."""
    return json_copy(msgspec.to_builtins(msg, builtin_types=(bytes,)))


def leaf_paths(value: Any, kind: type, path: tuple = ()) -> Iterator[tuple]:
    """Paths to every leaf of ``kind`` (floats: every float field, nested ones included)."""
    if isinstance(value, dict):
        for key, item in value.items():
            yield from leaf_paths(item, kind, (*path, key))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            yield from leaf_paths(item, kind, (*path, i))
    elif type(value) is kind:
        yield path


def set_path(obj: Any, path: tuple, value: Any) -> Any:
    obj = json_copy(obj)
    target = obj
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return obj


def json_copy(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: json_copy(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_copy(v) for v in obj]
    return obj


def random_msgpack_value(rng: random.Random, depth: int = 0) -> Any:
    pick = rng.randrange(10 if depth < 3 else 7)
    if pick == 0:
        return None
    if pick == 1:
        return rng.choice([True, False])
    if pick == 2:
        return rng.choice([0, -1, 1, 2**63 - 1, -(2**63), 2**64 - 1, rng.randint(-1000, 1000)])
    if pick == 3:
        return rng.choice([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, rng.uniform(-1e3, 1e3)])
    if pick == 4:
        return random_text(rng, rng.randint(0, 10))
    if pick == 5:
        return rng.randbytes(rng.randint(0, 16))
    if pick == 6:
        return rng.choice(["", "aggressive", "C_total", "w_coll"])
    if pick == 7:
        return [random_msgpack_value(rng, depth + 1) for _ in range(rng.randint(0, 4))]
    return {random_text(rng, 3): random_msgpack_value(rng, depth + 1)
            for _ in range(rng.randint(0, 4))}


def bit_mutate(rng: random.Random, data: bytes) -> bytes:
    buf = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(4)
        pos = rng.randrange(len(buf)) if buf else 0
        if op == 0 and buf:
            buf[pos] ^= 1 << rng.randrange(8)
        elif op == 1:
            buf[pos:pos] = rng.randbytes(rng.randint(1, 8))
        elif op == 2 and buf:
            del buf[pos : pos + rng.randint(1, 8)]
        else:
            buf = buf[: rng.randrange(len(buf) + 1)]
    return bytes(buf)


class Plan:
    """What to publish on one key, and what must come of it."""

    def __init__(self) -> None:
        self.items: list[tuple[bytes, str, str]] = []  # (payload, encoding, category)
        self.marks: list[int] = []
        self.expect: collections.Counter[str] = collections.Counter()

    def add(self, payload: bytes, encoding: str, category: str) -> None:
        self.items.append((payload, encoding, category))
        self.expect[category] += 1


def build_plan(rng: random.Random, msg_type: type, n: int, huge_mb: int) -> Plan:
    """``n`` payloads for ``msg_type``: garbage of every sort, valid messages interleaved."""
    topic, _, make, mark_field = TYPES[msg_type]
    tag = busmod.encoding_tag(msg_type)
    other_tag = busmod.encoding_tag(Control if msg_type is not Control else SceneState)
    base = builtins(make(1))
    float_paths = list(leaf_paths(base, float))
    int_paths = [p for p in leaf_paths(base, int) if p != (mark_field,)]
    str_paths = list(leaf_paths(base, str))
    fields = msgspec.structs.fields(msg_type)
    required = [f.encode_name for f in fields if f.required]
    plan = Plan()
    enc = msgspec.msgpack.encode

    # Every float field, nested ones included, gets NaN, +inf and -inf: all invalid.
    for path in float_paths:
        for value in (math.nan, math.inf, -math.inf):
            plan.add(enc(set_path(base, path, value)), tag, "invalid:non_finite")
    for name in NEGATIVE_INVALID.get(msg_type, ()):
        plan.add(enc({**base, name: -1}), tag, "invalid:negative_count")
        plan.add(enc({**base, name: -(2**63)}), tag, "invalid:negative_count")
    if msg_type is StyleStatus:
        plan.add(enc({**base, "rejections": {"schema": -3}}), tag, "invalid:negative_count")
    # Big payloads: garbage of 1-8 MB under the right tag (a valid huge one is interleaved).
    plan.add(rng.randbytes(huge_mb * 2**20), tag, "garbage:huge")
    if msg_type is CameraFrame:
        plan.add(enc({**base, "jpeg": JPEG + bytes(MAX_IMAGE_BYTES)}), tag, "invalid:image_too_big")
        plan.add(enc({**base, "width": 8192}), tag, "invalid:image_too_big")
        plan.add(enc({**base, "jpeg": jpeg_claiming(JPEG, 60000, 60000)}), tag,
                 "invalid:image_too_big")
    good_payloads = [enc(make(1))]
    while len(plan.items) < n:
        if len(plan.items) % 10 == 0:  # a valid message every 10th, each with its own mark
            mark = MARK + len(plan.marks)
            msg = make(mark)
            if len(plan.marks) == 3 and msg_type is SceneState:  # well-formed but over the size cap
                plan.add(enc(msgspec.structs.replace(msg, scenario="x" * (huge_mb * 2**20))), tag,
                         "invalid:oversize")
            plan.marks.append(mark)
            plan.add(enc(msg), tag, "valid")
            continue
        pick = rng.randrange(13)
        if pick == 0:
            plan.add(rng.randbytes(rng.randint(0, 512)), tag, "garbage:random_bytes")
        elif pick == 1:
            plan.add(enc(random_msgpack_value(rng)), tag, "garbage:wrong_shape")
        elif pick == 2:  # a map of made-up keys, or the fields as an array
            if rng.random() < 0.5:
                plan.add(enc({random_text(rng, 4) + "?": 1 for _ in range(rng.randint(0, 5))}),
                         tag, "garbage:wrong_shape")
            else:
                plan.add(enc(list(base.values())), tag, "garbage:wrong_shape")
        elif pick == 3:  # the encoding tag is wrong in one of three ways
            which = rng.randrange(3)
            payload = rng.choice(good_payloads)
            if which == 0:
                plan.add(payload, rng.choice(["text/plain", "", "application/json",
                                              "application/msgpack", "zenoh/bytes"]), "tag:encoding")
            elif which == 1:
                plan.add(payload, other_tag, "tag:type")
            else:
                other = rng.choice([v for v in (0, 1, SCHEMA_VERSION + 1, 99) if v != SCHEMA_VERSION])
                plan.add(payload, tag.replace(f"/v{SCHEMA_VERSION}", f"/v{other}"), "tag:version")
        elif pick == 4 and required:  # a required field missing
            raw = dict(base)
            del raw[rng.choice(required)]
            plan.add(enc(raw), tag, "invalid:missing_field")
        elif pick == 5 and (int_paths or float_paths):  # a number replaced by a string
            path = rng.choice(int_paths + float_paths)
            plan.add(enc(set_path(base, path, rng.choice(["1", "", "nan"]))), tag, "invalid:wrong_type")
        elif pick == 6 and str_paths:  # a string replaced by a list
            plan.add(enc(set_path(base, rng.choice(str_paths), [1, 2])), tag, "invalid:wrong_type")
        elif pick == 7 and int_paths:  # any int: negative, huge, float (unknown verdict)
            path = rng.choice(int_paths)
            value = rng.choice([-1, -(2**31), 2**63 - 1, 2**64 - 1, -(2**63), 0])
            plan.add(enc(set_path(base, path, value)), tag, "maybe:int_value")
        elif pick == 8 and any(isinstance(v, list) for v in base.values()):  # wrong lengths
            lists = [p for p in leaf_paths_lists(base)]
            path = rng.choice(lists)
            target = get_path(base, path)
            if target and isinstance(target[0], (int, float)) and path_is_point(path):
                new = target + [0.0] if rng.random() < 0.5 else target[:1]  # (x, y) -> 3 or 1
                plan.add(enc(set_path(base, path, new)), tag, "invalid:wrong_length")
            else:
                new = target + target[:1] if target and rng.random() < 0.5 else []
                plan.add(enc(set_path(base, path, new)), tag, "maybe:list_length")
        elif pick == 9:  # unknown extra field: ignored by design
            plan.add(enc({**base, "zz_extra": random_msgpack_value(rng)}), tag, "maybe:extra_field")
        else:  # byte-level damage of a valid payload
            plan.add(bit_mutate(rng, rng.choice(good_payloads)), tag, "maybe:bit_flip")
    return plan


def leaf_paths_lists(value: Any, path: tuple = ()) -> Iterator[tuple]:
    if isinstance(value, dict):
        for key, item in value.items():
            yield from leaf_paths_lists(item, (*path, key))
    elif isinstance(value, list):
        yield path
        for i, item in enumerate(value):
            yield from leaf_paths_lists(item, (*path, i))


def get_path(obj: Any, path: tuple) -> Any:
    for key in path:
        obj = obj[key]
    return obj


def path_is_point(path: tuple) -> bool:
    """A (x, y) tuple: a centreline or candidate point."""
    return len(path) >= 2 and isinstance(path[-1], int) and (
        "centerline" in path or "candidates" in path)


def test_fuzz_bus_every_message_type(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    rng = random.Random(4242)
    per_type = 1_120
    hook_errors: list[Any] = []
    old_hook = threading.excepthook
    threading.excepthook = lambda args: hook_errors.append(args)  # nothing may escape a thread
    try:
        plans: dict[type, Plan] = {}
        checks: dict[type, busmod.Queue] = {}
        service_subs: dict[type, busmod.Subscription] = {}
        delivered: dict[type, list[Any]] = collections.defaultdict(list)
        for i, (msg_type, (topic, kind, _, _)) in enumerate(TYPES.items()):
            plans[msg_type] = build_plan(rng, msg_type, per_type, huge_mb=1 + i % 8)
            key = b.topic_key(topic)
            checks[msg_type] = b.queue(key, maxsize=per_type + 10, msg_type=msg_type)
            if kind == "latest":
                service_subs[msg_type] = b.latest(key, msg_type=msg_type)
            elif kind == "queue":
                service_subs[msg_type] = b.queue(key, maxsize=64, msg_type=msg_type)
            else:
                service_subs[msg_type] = b.subscribe(key, delivered[msg_type].append, msg_type=msg_type)
        probe = a.publisher(PLANNER_PLAN)
        assert wait_until(lambda: probe.matched, 10.0)
        time.sleep(0.3)  # every subscriber's declaration reached the publishing session
        # Publish everything, the types interleaved, each key in its plan's order.
        queues = {t: collections.deque(p.items) for t, p in plans.items()}
        keys = {t: a.topic_key(TYPES[t][0]) for t in plans}
        start = time.monotonic()
        while queues:
            msg_type = rng.choice(list(queues))
            payload, encoding, _ = queues[msg_type].popleft()
            a.put_raw(keys[msg_type], payload, encoding)
            if not queues[msg_type]:
                del queues[msg_type]
        sent = {t: len(p.items) for t, p in plans.items()}
        for msg_type, sub in checks.items():
            assert wait_until(lambda: sub.received == sent[msg_type], 60.0), (
                msg_type.__name__, sub.received, sent[msg_type])
        for msg_type, sub in service_subs.items():
            assert wait_until(lambda: sub.received == sent[msg_type], 30.0), msg_type.__name__
        elapsed = time.monotonic() - start
        cb_subs = [s for s in service_subs.values() if isinstance(s, busmod.CallbackSubscription)]
        assert wait_until(lambda: all(len(s) == 0 for s in cb_subs), 10.0)
        time.sleep(0.05)

        total_sent = sum(sent.values())
        kinds: collections.Counter[str] = collections.Counter()
        categories: collections.Counter[str] = collections.Counter()
        print(f"\nbus fuzz: {total_sent} payloads in {elapsed:.1f} s over zenoh loopback")
        print(f"  {'type':<15} {'sent':>5} {'valid':>5} {'accepted':>8}  dropped by kind")
        for msg_type, plan in plans.items():
            sub = checks[msg_type]
            dropped = sub.dropped
            kinds.update(dropped)
            categories.update(plan.expect)
            n_dropped = sum(dropped.values())
            print(f"  {msg_type.__name__:<15} {sent[msg_type]:>5} {len(plan.marks):>5} "
                  f"{sub.accepted:>8}  {dict(sorted(dropped.items()))}")
            # Every sample was seen and either accepted or dropped and counted, by kind.
            assert sub.received == sent[msg_type]
            assert "overflow" not in dropped and "error" not in dropped, dropped
            assert sub.accepted + n_dropped == sent[msg_type]
            assert set(dropped) <= set(busmod.DROP_KINDS)
            # Wrong tags are dropped before decoding, each under its own kind.
            assert dropped.get("encoding", 0) == plan.expect["tag:encoding"]
            assert dropped.get("type", 0) == plan.expect["tag:type"]
            assert dropped.get("version", 0) == plan.expect["tag:version"]
            # Everything known to be bad was dropped; only valid or "maybe" items got through.
            known_bad = sum(c for k, c in plan.expect.items()
                            if k.split(":")[0] in ("invalid", "garbage", "tag"))
            maybe = sum(c for k, c in plan.expect.items() if k.startswith("maybe:"))
            assert n_dropped >= known_bad
            assert len(plan.marks) <= sub.accepted <= len(plan.marks) + maybe
            # The valid messages interleaved with the garbage all arrived, in order, intact.
            accepted = sub.drain()
            mark_field = TYPES[msg_type][3]
            marks = [getattr(m, mark_field) for m in accepted
                     if MARK <= getattr(m, mark_field) < MARK + per_type]
            assert marks == plan.marks, msg_type.__name__
            for msg in accepted:
                assert type(msg) is msg_type
                payload, tag = busmod.encode(msg)  # every accepted message re-validates
                assert busmod.decode(msg_type, payload, tag) == msg
            # The subscriber kind the service declares saw the same stream.
            svc = service_subs[msg_type]
            assert svc.accepted == sub.accepted
            assert svc.received == svc.accepted + sum(svc.dropped.values()) - svc.dropped.get("overflow", 0)
            if isinstance(svc, busmod.Latest):
                assert type(svc.peek()) is msg_type  # holds the newest accepted message
            if isinstance(svc, busmod.CallbackSubscription):
                assert svc.callback_errors == 0
                assert len(delivered[msg_type]) + svc.dropped.get("overflow", 0) == svc.accepted
        report("payloads by category", dict(categories))
        report("drops by kind (all types)", dict(kinds))
        assert total_sent >= 10_000
        assert not hook_errors, hook_errors
        assert all(k in kinds for k in ("encoding", "type", "version", "malformed", "invalid", "oversize"))
    finally:
        threading.excepthook = old_hook


def test_fuzz_query_replies(pair: tuple[Bus, Bus]) -> None:
    """The queried types (planner/weights, sim/camera_latest): bad replies never escape."""
    a, b = pair
    rng = random.Random(99)
    replies: collections.deque[tuple[bytes, str, bool]] = collections.deque()
    good, tag = busmod.encode(TYPES[WeightsInForce][2](MARK))
    key = a.topic_key("planner/weights")

    def on_query(query: Any) -> None:  # raw zenoh queryable answering what the test says
        payload, encoding, _ = replies[0]
        query.reply(key, payload, encoding=encoding)

    zq = a._session.declare_queryable(key, on_query)
    try:
        time.sleep(0.3)
        base = builtins(TYPES[WeightsInForce][2](1))
        counts: collections.Counter[str] = collections.Counter()
        n = 240
        for i in range(n):
            pick = i % 6
            if pick == 0:
                item = (good, tag, True)
            elif pick == 1:
                item = (rng.randbytes(rng.randint(0, 64)), tag, False)
            elif pick == 2:
                item = (good, busmod.encoding_tag(Control), False)
            elif pick == 3:
                item = (msgspec.msgpack.encode({**base, "weights": {"w_coll": math.nan}}), tag, False)
            elif pick == 4:
                item = (msgspec.msgpack.encode({**base, "age_s": math.inf}), tag, False)
            else:
                item = (bit_mutate(rng, good), tag, None)
            replies.clear()
            replies.append(item)
            result = b.query(key, timeout_s=2.0, msg_type=WeightsInForce)  # never raises
            if item[2] is True:
                assert result == TYPES[WeightsInForce][2](MARK)
            elif item[2] is False:
                assert result is None
            counts["valid reply" if result is not None else "no valid reply"] += 1
        dropped = b.dropped().get("<query replies>", {})
        report(f"query reply fuzz: {n} queries", {**counts, **{f"dropped:{k}": v for k, v in dropped.items()}})
        assert counts["valid reply"] >= n // 6
        assert sum(dropped.values()) == counts["no valid reply"]
    finally:
        zq.undeclare()
