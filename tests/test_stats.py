"""The intervals of services/eval/stats.py against values known by hand or from the literature."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.eval import stats as S


def test_wilson_matches_known_values() -> None:
    nine = S.wilson(9, 10)
    assert nine.value == 0.9 and nine.n == 10
    assert nine.lo == pytest.approx(0.5958, abs=1e-4) and nine.hi == pytest.approx(0.9821, abs=1e-4)
    none = S.wilson(0, 10)  # the normal approximation would give [0, 0]
    assert none.lo == 0.0 and none.hi == pytest.approx(0.2775, abs=1e-4)
    assert S.wilson(10, 10).hi == 1.0 and S.wilson(10, 10).lo == pytest.approx(0.7225, abs=1e-4)
    assert S.rate([True] * 9 + [False, None]) == nine  # None skipped


def test_empty_samples_give_nan() -> None:
    for interval in (S.wilson(0, 0), S.rate([]), S.bootstrap_mean([]), S.bootstrap_mean([math.nan, None]),
                     S.paired_difference([], [])):
        assert interval.n == 0 and all(math.isnan(v) for v in (interval.value, interval.lo, interval.hi))
    one = S.bootstrap_mean([3.0])
    assert one.value == 3.0 and one.n == 1 and math.isnan(one.lo) and one.text() == "3.00"
    with pytest.raises(ValueError, match="k must be within"):
        S.wilson(11, 10)


def test_bootstrap_mean_skips_nan_is_reproducible_and_covers_the_mean() -> None:
    values = [1.0, 2.0, math.nan, 3.0, None, 4.0, 10.0]
    interval = S.bootstrap_mean(values)
    assert interval.n == 5 and interval.value == pytest.approx(4.0)
    assert 1.0 <= interval.lo < 4.0 < interval.hi <= 10.0
    assert S.bootstrap_mean(values) == interval  # fixed seed: the same interval every time
    # the percentile interval of a large normal sample is close to mean ± 1.96 s / sqrt(n)
    x = np.random.default_rng(1).normal(5.0, 2.0, 400)
    big = S.bootstrap_mean(list(x))
    half = S.Z95 * x.std(ddof=1) / math.sqrt(len(x))
    assert big.lo == pytest.approx(x.mean() - half, abs=0.05) and big.hi == pytest.approx(x.mean() + half, abs=0.05)


def test_paired_difference_of_a_constant_shift_has_zero_width() -> None:
    a = [10.0, 14.0, 9.0, 20.0, 17.0]  # widely spread over seeds, so each run's own interval is wide
    b = [v + 0.5 for v in a]
    diff = S.paired_difference(a, b)
    assert diff.value == pytest.approx(0.5) and diff.lo == pytest.approx(0.5) and diff.hi == pytest.approx(0.5)
    assert diff.excludes_zero and diff.n == 5
    assert S.bootstrap_mean(a).hi > S.bootstrap_mean(b).lo  # unpaired, the two intervals overlap
    assert S.paired_difference(b, a).value == pytest.approx(-0.5)  # B − A, not A − B


def test_paired_difference_skips_pairs_with_a_missing_side_and_pairs_rates() -> None:
    diff = S.paired_difference([1.0, math.nan, 3.0, None], [2.0, 5.0, 4.0, 1.0])
    assert diff.n == 2 and diff.value == pytest.approx(1.0)
    # rates: two of ten seeds flip from failure to success, none the other way
    a = [True] * 8 + [False, False]
    b = [True] * 10
    flips = S.paired_difference(a, b)
    assert flips.value == pytest.approx(0.2) and flips.lo >= 0.0 and flips.hi <= 0.6
    same = S.paired_difference(a, a)
    assert same.value == 0.0 and not same.excludes_zero
    with pytest.raises(ValueError, match="one per seed"):
        S.paired_difference([1.0], [1.0, 2.0])


def test_interval_text() -> None:
    assert S.wilson(9, 10).text() == "0.90 [0.60, 0.98]"
    assert S.NAN.text() == "-"
    assert S.Interval(0.1, -0.2, 0.3, 10).text("+.2f") == "+0.10 [-0.20, +0.30]"
    assert S.Interval(-1e-12, -0.001, 0.0, 10).text("+.2f") == "+0.00 [+0.00, +0.00]"  # no "-0.00"


def test_interval_survives_json() -> None:
    from services.common import jsonio
    import json

    for interval in (S.wilson(9, 10), S.NAN, S.bootstrap_mean([2.0])):
        back = S.Interval.from_dict(json.loads(jsonio.dumps(interval.as_dict())))
        assert back.text() == interval.text() and back.n == interval.n
