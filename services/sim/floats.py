"""highway-env's scalar numpy arithmetic on Python floats, where this machine gives the same bits.

highway-env computes a lane's coordinates, a car's steering and its IDM acceleration with numpy
calls on single numbers (``np.dot`` of 2-vectors, ``np.clip``, ``np.arcsin``, ``np.power`` ...),
each costing a microsecond or more of dispatch. Python's ``math`` calls the same C library and its
arithmetic is the same IEEE arithmetic, so the same operations in the same order give the same
floats, faster. Whether they do on this machine is checked once, at import, on random samples of
what highway-env computes: ``VECTOR_PROJECTION`` (a 2-vector ``np.dot`` is the elementwise sum:
no fused multiply-add) and ``SCALAR_MATH`` (the transcendental functions, ``wrap_to_pi``'s
remainder, ``np.power``). Where a check fails, the fast traffic step (:mod:`services.sim.traffic`)
leaves that part to highway-env's own code.
"""

from __future__ import annotations

import math

import numpy as np


def elementwise_dot_is_numpy_dot() -> bool:
    """Whether ``x0*y0 + x1*y1`` in numpy arrays gives ``np.dot``'s value for 2-vectors, bit for bit,
    on this machine (its BLAS could fuse the multiply and add; then lanes are projected one
    entity at a time, as highway-env does)."""
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(2, 4096, 2)) * 300.0
    return bool(np.array_equal(x[:, 0] * y[:, 0] + x[:, 1] * y[:, 1], [np.dot(u, v) for u, v in zip(x, y)]))


VECTOR_PROJECTION = elementwise_dot_is_numpy_dot()


def scalar_math_is_numpys() -> bool:
    """Whether Python's ``math`` gives numpy's scalar values bit for bit, on this machine, for
    what highway-env's curved lanes and IDM cars compute (``np.sin``, ``np.cos``, ``np.tan``,
    ``np.arctan``, ``np.arcsin``, ``np.arctan2``, ``np.power``, ``np.linalg.norm`` of a 2-vector,
    and ``wrap_to_pi``'s float remainder); both normally call the C library. If not, curved lanes
    and IDM cars keep highway-env's own code."""
    rng = np.random.default_rng(1)
    angles = rng.uniform(-60.0, 60.0, 2048).tolist()
    points = (rng.uniform(-300.0, 300.0, (2048, 2))).tolist()
    two_pi = 2 * np.pi
    ratios = rng.uniform(-1.0, 1.0, 2048).tolist()
    bases = rng.uniform(0.0, 2.0, 2048).tolist()
    exponents = rng.uniform(3.0, 5.0, 2048).tolist()
    return (all(np.sin(a) == math.sin(a) and np.cos(a) == math.cos(a) and np.arctan(a / 20) == math.atan(a / 20)
                and np.tan(a / 80) == math.tan(a / 80) for a in angles)
            and all(np.arcsin(x) == math.asin(x) for x in ratios)
            and all(np.power(b, e) == b ** e and np.power(b * 9 - 9, 2) == (b * 9 - 9) * (b * 9 - 9)
                    for b, e in zip(bases, exponents))
            and all(np.arctan2(np.float64(y), np.float64(x)) == math.atan2(y, x)
                    and np.linalg.norm(np.array([x, y])) == math.sqrt(x * x + y * y)
                    and (np.float64(x) + np.pi) % two_pi == (x + math.pi) % two_pi for x, y in points))


SCALAR_MATH = VECTOR_PROJECTION and scalar_math_is_numpys()
PI, TWO_PI = math.pi, 2 * math.pi  # np.pi and 2 * np.pi, the same floats


def wrap_to_pi(x: float) -> float:
    """highway-env's ``utils.wrap_to_pi`` on a Python float."""
    return ((x + PI) % TWO_PI) - PI


def clip(x, low, high) -> np.float64:
    """``np.clip`` of one number, as a numpy float: a bound only where ``x`` is strictly beyond it
    (so NaN, and a zero's sign at an equal bound, are kept); numpy's own for an integer ``x``."""
    if isinstance(x, (int, np.integer)):
        return np.clip(x, low, high)
    x = low if x < low else x
    return np.float64(high if x > high else x)


def power(base: float, exponent: float) -> float:
    """``np.power`` of two numbers: the C library's ``pow``, as Python's ``**``, but for numpy's
    square (``x * x``)."""
    return base * base if exponent == 2 else base ** exponent
