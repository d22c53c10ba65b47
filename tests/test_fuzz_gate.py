"""Fuzzing the planner's style gate: :class:`StyleGate` gets >= 10,000 WeightUpdate-like inputs,
many built past ``__post_init__``; after every call the weights in force are valid.

Seeded RNGs (reproducible, no hypothesis shrinking time): every run feeds the same inputs.
The test asserts its counts and prints them (``pytest -s`` shows them); the helpers shared
by the fuzz tests are in ``tests/fuzzing.py``.
"""

from __future__ import annotations

import collections
import logging
import math
import random
import types
from decimal import Decimal
from typing import Any

import msgspec
import numpy as np
import pytest

from services.common import weights as W
from services.common.weights import Adjustment
from services.common.contract.style import WeightUpdate
from services.planner.style_gate import StyleGate
from tests.fuzzing import (
    BAD_LEVELS,
    BAD_STYLES,
    BAD_TYPED_WEIGHTS,
    LEVELS,
    UNKNOWN_WEIGHTS,
    check_weights_in_force,
    random_adjustments,
    random_factor,
    report,
)


pytestmark = pytest.mark.slow  # fuzzing: tens of thousands of inputs, real zenoh sessions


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
