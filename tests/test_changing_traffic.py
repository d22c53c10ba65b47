"""highway-commute: a road whose traffic changes character within the episode (a slow zone), its
context labels, and the per-context and switch figures of an episode."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.eval.closed_loop import run_episode, summarise_episode
from services.eval import contexts
from services.eval.report import intervals, paired
from services.sim.adapter import HighwaySim
from services.sim.scenarios import BENCHMARK_SCENARIOS, CHANGING_SCENARIOS, SCENARIOS
from services.sim.zones import CLEAR_BEFORE_M, FREE_SPEED_MPS


def test_the_commute_fills_its_zone_on_every_lane_and_paces_the_cars_by_where_they_are():
    sim = HighwaySim("highway-commute", seed=1000, render=False)
    try:
        sim.reset()
        zone, road, ego = sim._zone, sim.unwrapped.road, sim.ego_vehicle
        assert zone.start_x > ego.position[0]
        inside = [v for v in road.vehicles if zone.contains(v.position[0])]
        assert {v.lane_index[2] for v in inside} == {0, 1, 2, 3}
        assert len(inside) >= 4 * (zone.end_x - zone.start_x) / SCENARIOS["highway-commute"].zone.spacing_m * 0.8
        # only the queue is in the zone and just before it: highway-env's faster cars would run into it
        near = [v for v in road.vehicles if v is not ego and zone.start_x - CLEAR_BEFORE_M <= v.position[0]]
        queue = [v for v in near if v.position[0] <= zone.end_x]
        assert queue and all(v.speed == zone.speed_mps for v in queue)
        assert all(FREE_SPEED_MPS[0] <= zone.free_speeds[id(v)] <= FREE_SPEED_MPS[1] for v in queue)
        assert all(id(v) in zone.free_speeds for v in road.vehicles)
        sim.step(None)
        for v in road.vehicles:
            if v is not ego:
                expected = zone.speed_mps if zone.contains(v.position[0]) else zone.free_speeds[id(v)]
                assert v.target_speed == expected
    finally:
        sim.close()


def test_the_expert_drives_free_then_dense_then_free_and_is_slower_in_the_dense_part():
    record = run_episode("highway-commute", 1000, "expert")
    labels = [c for i, c in enumerate(record.contexts) if i == 0 or c != record.contexts[i - 1]]
    assert labels == ["free", "dense", "free"]
    figures = summarise_episode(record, None)["per_context"]
    assert figures["dense"]["mean_speed_mps"] < 0.7 * figures["free"]["mean_speed_mps"]
    assert figures["dense"]["share"] + figures["free"]["share"] == pytest.approx(1.0)
    assert 0.15 < figures["dense"]["share"] < 0.5


def test_roads_without_parts_have_no_context_and_all_means_the_benchmark_five():
    assert CHANGING_SCENARIOS == ("highway-commute",)
    assert "highway-commute" not in BENCHMARK_SCENARIOS and len(BENCHMARK_SCENARIOS) == 5
    sim = HighwaySim("highway-4-2.0", seed=1, render=False)
    try:
        sim.reset()
        assert sim.context() == ""
    finally:
        sim.close()
    assert "per_context" not in summarise_episode(run_episode("merge", 1000, "expert"), None)


def test_context_figures_split_the_steps_by_label():
    labels = ["free"] * 6 + ["dense"] * 4
    speeds = [20.0] * 6 + [5.0] * 4
    thw = [3.0, 3.0, math.nan, 3.0, 3.0, 3.0, 0.5, 0.5, 2.0, math.nan]
    a_t = np.array([0, 0, 0, 0, 0, -5.0, -5.0, 0, -5.0, 0])
    j_t = np.array([1.0] * 6 + [2.0] * 4)
    step_m = np.array([0.0] + [2.0] * 5 + [0.5] * 4)
    out = contexts.context_figures(labels, speeds, thw, a_t, j_t, step_m)
    assert out["free"]["share"] == 0.6 and out["dense"]["mean_speed_mps"] == 5.0
    assert out["dense"]["headway_under_1s_share"] == pytest.approx(2 / 4)
    assert out["dense"]["rms_jerk_mps3"] == pytest.approx(2.0)
    # braking onsets: one in the free part (step 5), two in the dense part (6 continues it, 8 new)
    assert out["free"]["hard_braking_per_km"] == pytest.approx(1 / 0.010)
    assert out["dense"]["hard_braking_per_km"] == pytest.approx(1 / 0.002)


def test_switch_figures_count_switches_and_split_the_jerk_after_them():
    styles = [None] * 5 + ["aggressive"] * 20 + ["conservative"] * 30 + ["aggressive"] * 5
    j_t = np.where(np.isin(np.arange(60), list(range(25, 45))), 3.0, 1.0)
    out = contexts.switch_figures(styles, j_t, 0.1)
    assert out["style_switches"] == 2  # base -> aggressive is the first style, not a switch
    pooled = contexts.pool_switches([{"switching": out}, {"switching": out}])
    assert pooled["style_switches"] == 4
    assert pooled["switches_per_30s"] == pytest.approx(30.0 * 4 / 12.0)
    # 20 steps after the switch at 25 (jerk 3) and 5 after the one at 55 (jerk 1)
    assert pooled["rms_jerk_after_switch_mps3"] == pytest.approx(math.sqrt((20 * 9 + 5) / 25))
    assert pooled["rms_jerk_rest_mps3"] == pytest.approx(1.0)


def test_per_context_figures_get_intervals_and_paired_differences():
    eps = [{"seed": s, "per_context": {"dense": {"mean_speed_mps": 5.0 + s % 3}}} for s in range(8)]
    other = [{"seed": s, "per_context": {"dense": {"mean_speed_mps": 6.0 + s % 3}}} for s in range(8)]
    assert intervals(eps)["per_context.dense.mean_speed_mps"]["n"] == 8
    diff = paired({"per_episode": eps}, {"per_episode": other},
                  [("per_context.dense.mean_speed_mps", "", "")])
    assert diff["seeds"] == 8 and diff["per_context.dense.mean_speed_mps"]["value"] == pytest.approx(1.0)


@pytest.mark.parametrize("seed", [1005, 1008, 1012])  # seeds whose queue once spawned in front of faster cars
def test_no_car_of_the_commute_runs_into_the_queue(seed: int):
    sim = HighwaySim("highway-commute", seed, expert=True, render=False)
    try:
        sim.reset()
        while not sim.done:
            sim.step(None)
        assert not any(v.crashed for v in sim.unwrapped.road.vehicles)
    finally:
        sim.close()


def test_context_lags_time_the_style_after_each_change_of_context():
    contexts_ = ["free"] * 10 + ["dense"] * 10 + ["free"] * 10
    styles = [None] * 2 + ["aggressive"] * 13 + ["conservative"] * 15
    # free -> dense at 10, the style follows at 15 (0.5 s); dense -> free at 20, never followed
    assert contexts.context_lags(contexts_, styles, 0.1) == [pytest.approx(0.5), None]
    # conservative before the queue begins (a switch that saw it coming): no lag; back to
    # aggressive 0.3 s after the road frees
    early = [None] * 2 + ["aggressive"] * 6 + ["conservative"] * 15 + ["aggressive"] * 7
    assert contexts.context_lags(contexts_, early, 0.1) == [0.0, pytest.approx(0.3)]
    assert contexts.context_lags(contexts_, [None] * 30, 0.1) == [None, None]
    pooled = contexts.pool_switches([{"switching": contexts.switch_figures(styles, np.zeros(30), 0.1),
                                      "context_lags_s": [0.5, None]}])
    assert pooled["context_changes"] == 2 and pooled["style_follows_within_10s"] == 0.5
    assert pooled["context_lag_s_median"] == pytest.approx(0.5)
