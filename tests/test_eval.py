import json
import math

import numpy as np
import pytest

from services.cli import main
from services.eval import metrics as M
from services.eval.closed_loop import evaluate


def test_comfort_bounds_and_metric():
    dt = 0.1
    t = np.arange(0, 5, dt)
    smooth = M.kinematics_from_states(20 + 1.0 * t, np.zeros_like(t), dt)
    assert M.within_comfort_bounds(smooth).all()
    harsh = M.kinematics_from_states(20 - 6.0 * t, np.zeros_like(t), dt)
    assert not M.within_comfort_bounds(harsh).any()
    assert M.comfort_metric(smooth, smooth) == 0.0
    # a_t differs by 1 m/s² throughout: Σ_T ∫ 1 dt over T = 1, 2, 3 s = 6
    other = M.kinematics_from_states(20 + 2.0 * t, np.zeros_like(t), dt)
    assert M.comfort_metric(other, smooth) == pytest.approx(6.0, rel=1e-6)


def test_temporal_consistency_zero_for_a_plan_followed_exactly():
    t = 0.5 * np.arange(1, 7)
    plan = np.stack([20 * t, np.zeros(6)], -1)
    # after 0.1 s at 20 m/s the ego is 2 m further; the same constant-speed plan continues
    d = M.plan_shift_distance(plan, plan, (0.0, 0.0, 0.0), (2.0, 0.0, 0.0), 0.1)
    assert d == pytest.approx(0.0, abs=1e-9)
    d2 = M.plan_shift_distance(plan, plan + [0.0, 1.0], (0.0, 0.0, 0.0), (2.0, 0.0, 0.0), 0.1)
    assert d2 == pytest.approx(1.0)


@pytest.mark.slow
def test_fts_episode_report_has_the_documented_keys(tmp_path):
    out = tmp_path / "r.json"
    assert main(["eval", "--planner", "fts", "--scenario", "merge", "--seeds", "1", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    for key in (
        "scenario", "planner", "episodes", "success_rate", "collision_rate", "offroad_rate",
        "mean_speed_mps", "progress_m", "comfort_rate_executed", "comfort_rate_plans",
        "comfort_metric", "temporal_consistency_m", "planner_latency_ms", "per_episode",
        "fallback_rate", "escape_rate", "start_rate", "back_off_rate", "slower_rate",
    ):
        assert key in report
    assert report["start_rate"] == 0.0  # FTS has no start member
    assert report["episodes"] == 1 and report["per_episode"][0]["seed"] == 1000
    assert set(report["planner_latency_ms"]) == {"p50", "p99"}
    assert report["progress_m"] > 50
    assert math.isfinite(report["comfort_metric"])
    # where the executed motion leaves the comfort bounds, counted so that episodes add up
    outside = report["per_episode"][0]["comfort_outside"]
    assert report["comfort_outside"] == outside
    assert outside["samples"] == report["per_episode"][0]["steps"] + 1
    assert outside["outside"] == outside["in_spawn"] + outside["after_spawn"] >= outside["braking"]
    assert report["comfort_rate_executed"] == 1.0 - outside["outside"] / outside["samples"]
    # where it comes from: the command as given, the commit, the machine
    assert report["command"] == f"comdrive eval --planner fts --scenario merge --seeds 1 --out {out}"
    assert report["commit"] and report["machine"]["cpu_count"] >= 1


def test_eval_rejects_unknown_planner_and_scenario():
    with pytest.raises(SystemExit, match="unknown planner"):
        main(["eval", "--planner", "nope", "--seeds", "1"])
    with pytest.raises(SystemExit, match="unknown scenario"):
        main(["eval", "--scenario", "moon", "--seeds", "1"])
    with pytest.raises(ValueError):
        evaluate("merge", "nope", [1000])


def test_comfort_outside_counts_the_spawn_and_the_hard_braking_apart():
    dt = 0.1
    speed = np.concatenate([25.0 - 6.0 * dt * np.arange(15), np.full(30, 16.6)])  # braking at 6 m/s² for 1.5 s
    heading = np.zeros_like(speed)
    k = M.kinematics_from_states(speed, heading, dt)
    counts = M.comfort_outside(k)
    ok = M.within_comfort_bounds(k)
    assert counts["samples"] == len(speed) and counts["outside"] == int((~ok).sum()) > 0
    assert counts["in_spawn"] == counts["outside"] and counts["after_spawn"] == 0
    assert counts["braking"] >= 10  # the braking samples themselves, not only the jerk at its ends
    late = M.comfort_outside(k, spawn_s=0.0)
    assert late["in_spawn"] == 0 and late["after_spawn"] == counts["outside"]
