"""`comdrive bench bus`: the project's hop and its raw zenoh baseline, and the lane-point check
that the hop's decode relies on."""

import math
import struct

import msgspec
import pytest

from services.bench.bus import hop_latency
from services.common.contract.scene import LaneGeometry, SceneState
from tests.conftest import make_scene


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("where", [0, 7, 40])
def test_a_non_finite_lane_point_is_rejected_wherever_it_is(bad, where):
    points = [(float(i), 0.5 * i) for i in range(41)]
    points[where] = (points[where][0], bad)
    with pytest.raises(ValueError, match="must be finite"):
        LaneGeometry.from_points(id="a>b#0", points=points, width_m=4.0, speed_limit_mps=30.0)


def test_finite_lane_points_whose_sum_overflows_are_still_accepted():
    lane = LaneGeometry.from_points(id="a>b#0", points=[(1e308, 1e308), (1e308, 1e308)], width_m=4.0,
                                    speed_limit_mps=30.0)
    assert lane.centerline[1].tolist() == [1e308, 1e308]


def test_a_packed_centreline_survives_the_wire_bit_for_bit_and_bad_packing_is_rejected():
    points = [(0.1 * i, -3.7 + 1e-9 * i) for i in range(42)]
    lane = LaneGeometry.from_points(id="a>b#0", points=points, width_m=4.0, speed_limit_mps=30.0)
    scene = make_scene(lanes=[lane, lane])
    back = msgspec.msgpack.decode(msgspec.msgpack.encode(scene), type=SceneState).lanes[1]
    assert back.centerline.tolist() == [list(p) for p in points]
    assert not back.centerline.flags.writeable
    good = msgspec.to_builtins(scene, builtin_types=(bytes,))
    nan = lane.centerline_xy[:-8] + struct.pack("<d", math.nan)
    for packed, why in [(lane.centerline_xy[:-8], "whole number"), (lane.centerline_xy[:16], "length >= 32"),
                        (nan, "centreline must be finite")]:
        bad = dict(good, lanes=[good["lanes"][0], [*good["lanes"][1][:1], packed, *good["lanes"][1][2:]]])
        with pytest.raises(msgspec.ValidationError, match=why):
            msgspec.msgpack.decode(msgspec.msgpack.encode(bad), type=SceneState)
    with pytest.raises(ValueError, match=r"\(M, 2\)"):
        LaneGeometry.from_points(id="a", points=[0.0, 1.0, 2.0], width_m=4.0, speed_limit_mps=30.0)
    with pytest.raises(ValueError, match=">= 2 points"):
        LaneGeometry.from_points(id="a", points=[(0.0, 1.0)], width_m=4.0, speed_limit_mps=30.0)


@pytest.mark.slow
def test_hop_bench_reports_both_bus_paths_and_their_raw_baseline_of_the_same_size():
    result = hop_latency(n=60, rate_hz=200.0, rounds=2)
    assert result["hop_messages"] == result["raw_messages"] == 120
    assert len(result["hop_per_round"]) == 2
    for key in ("hop_p50_ms", "hop_p99_ms", "queued_hop_p50_ms", "queued_hop_p99_ms", "raw_p50_ms", "raw_p99_ms"):
        assert 0.0 < result[key] < 1000.0
    assert result["hop_vs_raw_p50"] == pytest.approx(result["hop_p50_ms"] / result["raw_p50_ms"])
    assert result["queued_hop_vs_raw_p99"] == pytest.approx(result["queued_hop_p99_ms"] / result["raw_p99_ms"])
    assert result["hop_payload_bytes"] > 1000  # a real scene, not a toy payload
