"""The validation helpers of the message contract, shared by its modules: constrained types that
msgspec's decoder checks in C, and the finite-float checks of the ``__post_init__`` s.

A finite check sums first: a NaN or an infinity makes the sum non-finite, so a finite sum proves
every value finite in one C-level pass, and only a non-finite one is searched value by value for
the culprit (or turns out to be finite values whose sum overflowed). The scene's decode cost,
which this keeps low, is measured in docs/design/bus.md, "Scene payload".

Weight *semantics* (level ranges, ``w_coll`` never lowered) are not checked here: the planner
runs every update through :func:`services.common.weights.apply`, the single gate, and reports
its reason when it rejects one.
"""

from __future__ import annotations

import itertools
import math
import sys
from typing import Annotated

import msgspec

from services.common.weights import Adjustment

#: A finite float, checked by msgspec's decoder in C (NaN and ±inf fail the bounds); the structs
#: decoded by the dozen in every scene use these instead of a ``__post_init__`` (a Python call
#: per agent is far dearer: docs/design/bus.md, "Scene payload").
Finite = Annotated[float, msgspec.Meta(ge=-sys.float_info.max, le=sys.float_info.max)]
#: A finite float > 0 (a vehicle's size).
Positive = Annotated[float, msgspec.Meta(gt=0.0, le=sys.float_info.max)]
#: An index or count >= 0.
NonNegative = Annotated[int, msgspec.Meta(ge=0)]


def check_finite(name: str, *values: float) -> None:
    """Raise ValueError naming ``name`` and the value unless every value is finite."""
    if math.isfinite(sum(values)):
        return
    for value in values:
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value!r}")


def check_points(name: str, points: list[tuple[float, float]]) -> None:
    """Raise ValueError naming ``name`` unless every coordinate of ``points`` is finite."""
    if math.isfinite(sum(itertools.chain.from_iterable(points))):
        return
    for point in points:
        check_finite(name, *point)


def check_weights(name: str, weights: dict[str, float]) -> None:
    """Raise ValueError naming the weight unless every value of ``weights`` is finite."""
    for weight, value in weights.items():
        if not math.isfinite(value):
            raise ValueError(f"{name}: weight {weight} must be finite, got {value!r}")


def check_adjustment_factors(name: str, adjustments: list[Adjustment]) -> None:
    """Raise ValueError naming the weight unless every adjustment's factor is finite."""
    for adj in adjustments:
        if not math.isfinite(adj.factor):
            raise ValueError(f"{name}: factor for {adj.weight} must be finite, got {adj.factor!r}")
