"""The diagnosis of cycles without a learned plan (services/eval/fallbacks.py, `comdrive bench fallbacks`)."""

from __future__ import annotations

import numpy as np

from services.bench.fallbacks import run_fallback_bench, summarise
from services.eval.fallbacks import diagnose
from tests.conftest import road_ctx, straight


def test_a_slower_car_ahead_is_the_agent_margin_and_the_best_misses_by_its_time_gap():
    # 20 m/s behind a car 20 m ahead at 19 m/s: the full margin (2 m + 1 s of speed) fails at once,
    # no box touches within 3 s; the plan that brakes hardest keeps a shorter gap
    ctx = road_ctx(agents=[(20.0, 0.0, 19.0)], ego_speed=20.0)
    plans = np.stack([straight(20.0, a) for a in (0.0, -0.5, -1.0, -2.0)])
    d = diagnose(plans, 4, ctx, step=7, chosen="fallback", any_kept=False)
    assert d.cause == "margin" and d.first_rules == {"margin": 4}
    assert d.best_rule == "margin" and d.best_free_gap_s is not None and d.best_free_gap_s < 1.0
    assert d.best_first_violation_s >= 0.5
    assert d.headway_band == "leader <1 s" and d.speed_band == "fast >=18 m/s" and not d.car_beside
    assert d.slower_keeps_mps2 is None  # inside the margin from the first waypoint, whatever the pace


def test_a_path_that_closes_too_fast_keeps_the_margin_driven_slower():
    # 20 m/s towards a car 40 m ahead at 12 m/s: the plans break the margin after a second or so;
    # along the same path, braking 2 to 4 m/s² more keeps it
    ctx = road_ctx(agents=[(40.0, 0.0, 12.0)], ego_speed=20.0)
    plans = np.stack([straight(20.0, a) for a in (0.0, -0.5, -1.0)])
    d = diagnose(plans, 3, ctx, step=3, chosen="fallback", any_kept=True)
    assert d.cause == "margin" and d.best_first_violation_s > 0.5
    assert d.slower_keeps_mps2 in (1.0, 2.0, 4.0)


def test_plans_off_the_road_are_named_so():
    ctx = road_ctx(ego_speed=10.0)
    plans = np.stack([straight(10.0, y=y) for y in (9.0, 10.0, 12.0)])  # beyond the last lane's edge
    d = diagnose(plans, 3, ctx, step=0, chosen="fallback", any_kept=True)
    assert d.cause == "offroad" and d.best_free_gap_s is None
    assert d.slower_keeps_mps2 is None  # slower along a path off the road is still off the road


def test_only_the_model_candidates_are_judged_and_a_clear_road_is_none():
    ctx = road_ctx(agents=[(3.0, 4.0, 10.0)], ego_speed=10.0)
    plans = np.stack([straight(10.0), straight(10.0), straight(10.0, y=30.0)])  # the last is not the model's
    d = diagnose(plans, 2, ctx, step=0, chosen="start", any_kept=True)
    assert d.cause == "none" and d.first_rules == {"none": 2} and d.car_beside


def test_the_bench_counts_every_cycle_without_a_learned_plan():
    figures = run_fallback_bench(["merge"], seeds=1)["fallbacks"]
    episode = figures["per_episode"][0]
    assert sum(n for *_, n in episode["bands"]) == episode["steps"] > 0
    assert len(episode["diagnoses"]) == episode["fallbacks"] + episode["starts"]
    row = figures["rows"][0]
    assert row == summarise("merge", [episode])
    assert row["without_learned_rate"] == (episode["fallbacks"] + episode["starts"]) / episode["steps"]
    assert sum(cell["cycles"] for cell in row["by_band"]["speed_band"].values()) == episode["steps"]
