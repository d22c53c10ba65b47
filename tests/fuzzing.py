"""What the fuzz tests (``tests/test_fuzz_*.py``) share: the invariant of the weights in force,
random adjustments and text, and the report of the counts.
"""

from __future__ import annotations

import math
import random
import string
from typing import Any

from services.common import weights as W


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


UNKNOWN_WEIGHTS = ["w_comfort", "W_COLL", "w_coll ", " w_dis", "", "w_jerk", "speed", "w_", "wcoll",
                   "w_ｃoll", "w_coll\x00"]


BAD_TYPED_WEIGHTS: list[Any] = [None, 3, 1.5, True, ["w_coll"], {"w": 1}]


BAD_LEVELS: list[Any] = ["IV", "i", "", "I ", "1", "II.", "iii", None, 1, 2.0, ["I"], True]


BAD_STYLES: list[Any] = ["", "Aggressive", "sporty", "conservative ", "CONSERVATIVE", None, 1,
                         ["aggressive"], {"style": "aggressive"}, True]


def bit_mutate(rng: random.Random, data: bytes) -> bytes:
    """``data`` with one to four random edits: a bit flipped, bytes inserted or deleted, a cut."""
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
