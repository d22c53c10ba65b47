import math

import pytest

from services.common import weights as W
from services.common.weights import Adjustment as A


def test_base_weights_are_the_papers():
    assert W.BASE_WEIGHTS == {
        "w_coll": 5.0, "w_dev": 3.5, "w_dis": 1.5, "w_speed": 2.5,
        "w_lat": 1.5, "w_lon": 4.5, "w_cent": 3.0,
    }
    assert W.LEVEL_RANGES == {"I": (1.5, 3.0), "II": (1.0, 1.4), "III": (0.1, 0.9)}


def test_reset_then_adjust_starts_from_base_each_time():
    first = W.apply(W.BASE_WEIGHTS, [A("w_speed", "I", 2.0)])
    assert first["w_speed"] == 5.0
    second = W.apply(W.BASE_WEIGHTS, [A("w_lon", "III", 0.5)])
    assert second["w_speed"] == 2.5  # not carried over from the first update
    assert second["w_lon"] == 2.25
    assert {k: v for k, v in second.items() if k != "w_lon"} == {
        k: v for k, v in W.BASE_WEIGHTS.items() if k != "w_lon"
    }


@pytest.mark.parametrize("level,factor", [("I", 1.49), ("I", 3.01), ("II", 0.99), ("II", 1.41), ("III", 0.05), ("III", 0.95)])
def test_factor_outside_level_range_rejects(level, factor):
    with pytest.raises(W.WeightUpdateError, match="outside level"):
        W.apply(W.BASE_WEIGHTS, [A("w_dis", level, factor)])


@pytest.mark.parametrize("level,factor", [("I", 1.5), ("I", 3.0), ("II", 1.0), ("II", 1.4), ("III", 0.1), ("III", 0.9)])
def test_range_edges_are_inclusive(level, factor):
    assert W.apply(W.BASE_WEIGHTS, [A("w_dis", level, factor)])["w_dis"] == pytest.approx(1.5 * factor)


def test_w_coll_never_lowered():
    with pytest.raises(W.WeightUpdateError, match="w_coll"):
        W.apply(W.BASE_WEIGHTS, [A("w_coll", "III", 0.5)])
    assert W.apply(W.BASE_WEIGHTS, [A("w_coll", "I", 2.0)])["w_coll"] == 10.0


def test_invalid_adjustment_rejects_the_whole_update():
    good = A("w_speed", "I", 2.0)
    for bad in (A("w_fun", "I", 2.0), A("w_dis", "IV", 1.0), A("w_dis", "I", math.nan), A("w_speed", "I", 2.5)):
        with pytest.raises(W.WeightUpdateError):
            W.apply(W.BASE_WEIGHTS, [good, bad])


def test_unknown_weight_reason_names_valid_weights():
    with pytest.raises(W.WeightUpdateError) as err:
        W.apply(W.BASE_WEIGHTS, [A("w_fun", "I", 2.0)])
    assert "w_fun" in err.value.reason and "w_coll" in err.value.reason


def test_base_must_name_every_weight():
    with pytest.raises(W.WeightUpdateError):
        W.apply({"w_coll": 5.0}, [])


def test_apply_does_not_mutate_base():
    base = W.base_weights()
    W.apply(base, [A("w_lat", "I", 3.0)])
    assert base == W.BASE_WEIGHTS
