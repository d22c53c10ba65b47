"""Open-loop metrics on hand-built cases, and the runner on one short regenerated test episode."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.eval.collect import collect_episode
from services.eval.open_loop import (
    OpenLoopError,
    collisions_at_horizons,
    format_report,
    l2_at_horizons,
    plan_comfort_metric,
    WARMUP_STEPS,
    run_open_loop,
)
from tests.conftest import train_tiny_checkpoint

T = 0.5 * np.arange(1, 7)
STRAIGHT = np.stack([20.0 * T, np.zeros(6)], axis=1)  # 20 m/s straight ahead, (6, 2)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_l2_zero_for_the_target_and_measured_at_waypoints_2_4_6():
    assert l2_at_horizons(STRAIGHT, STRAIGHT) == {"1s": 0.0, "2s": 0.0, "3s": 0.0}
    off = STRAIGHT + np.stack([np.zeros(6), np.arange(6.0)], axis=1)  # lateral error k m at waypoint k+1
    assert l2_at_horizons(off, STRAIGHT) == pytest.approx({"1s": 1.0, "2s": 3.0, "3s": 5.0})
    assert plan_comfort_metric(STRAIGHT, STRAIGHT) == 0.0


def _agent_at(point, present_at):
    """One 5 × 2 m agent standing at ``point`` at the waypoints in ``present_at``."""
    future = np.tile(np.asarray(point, float), (1, 6, 1))  # (1, 6, 2)
    mask = np.zeros((1, 6), bool)
    mask[0, list(present_at)] = True
    return future, mask, np.zeros((1, 6)), np.array([5.0]), np.array([2.0])


def test_collision_counted_from_the_horizon_it_happens_at():
    # the plan passes (40, 0) at 2 s; the agent is there exactly then
    hit = collisions_at_horizons(STRAIGHT, *_agent_at(STRAIGHT[3], [3]))
    assert hit == {"1s": False, "2s": True, "3s": True}
    # an agent present there only at 3 s, when the ego is 20 m further: no contact
    assert not any(collisions_at_horizons(STRAIGHT, *_agent_at(STRAIGHT[3], [5])).values())
    # masked out (not present at any time): nothing
    assert not any(collisions_at_horizons(STRAIGHT, *_agent_at(STRAIGHT[3], [])).values())
    # at the last waypoint only
    assert collisions_at_horizons(STRAIGHT, *_agent_at(STRAIGHT[5], [5])) == {
        "1s": False, "2s": False, "3s": True}
    # beside the path by a lane (4 m): bare boxes (2 m wide) do not touch
    assert not any(collisions_at_horizons(STRAIGHT, *_agent_at(STRAIGHT[3] + [0, 4.0], range(6))).values())
    # heading matters: an agent across the lane 3 m to the side reaches into the path
    future, mask, _, length, width = _agent_at(STRAIGHT[1] + [0, 3.0], [1])
    assert collisions_at_horizons(STRAIGHT, future, mask, np.full((1, 6), np.pi / 2), length, width)["1s"]
    assert not collisions_at_horizons(STRAIGHT, future, mask, np.zeros((1, 6)), length, width)["1s"]
    no_agents = collisions_at_horizons(STRAIGHT, np.zeros((0, 6, 2)), np.zeros((0, 6), bool),
                                       np.zeros((0, 6)), np.zeros(0), np.zeros(0))
    assert not any(no_agents.values())


def _test_dir(tmp_path, scenario="merge", seed=900):
    meta = {"scenarios": [scenario], "splits": {"test": {"seeds": [seed, seed], "episodes": 1}}}
    (tmp_path / "meta.json").write_text(json.dumps(meta))
    return tmp_path


@pytest.mark.slow  # drives an episode in the sim
def test_runner_on_a_short_regenerated_episode(tmp_path):
    data = _test_dir(tmp_path)
    arrays = collect_episode("merge", 900, duration_s=5.0)
    np.savez(tmp_path / "test.npz", **arrays)
    calls = []
    report = run_open_loop("fts", data, stride=4, progress=lambda *a: calls.append(a), duration_s=5.0)
    steps = range(0, len(arrays["target"]), 4)
    n, n_cold = len(steps), sum(1 for k in steps if k < WARMUP_STEPS)  # steps 0, 4, 8: no history yet
    assert n_cold == 3 and WARMUP_STEPS == 10
    assert report["samples"] == n - n_cold and report["planner"] == "fts"
    assert report["cold_start"]["samples"] == n_cold and report["variant"]["warmup_steps"] == WARMUP_STEPS
    assert calls == [(0, 1, 0), (1, 1, n - n_cold)]
    for key in ("l2_m", "collision_rate_pct"):
        assert set(report[key]) == {"1s", "2s", "3s", "avg"}
        assert report[key]["avg"] == pytest.approx(np.mean([report[key][h] for h in ("1s", "2s", "3s")]))
    assert report["l2_m"]["1s"] <= report["l2_m"]["3s"]
    assert report["regenerated_check"] == {"checked": n, "mismatched": 0}
    assert report["variant"]["stride"] == 4 and np.isfinite(report["comfort_metric"])
    assert "merge" in format_report(report) and "cold (<10)" in format_report(report)
    json.dumps(report)  # plain JSON
    every = run_open_loop("fts", data, stride=4, duration_s=5.0, warmup_steps=0)
    assert every["samples"] == n and every["cold_start"]["samples"] == 0
    assert "cold" not in format_report(every)

    arrays["target"] = arrays["target"] + 1.0  # a stored split that does not match the re-run
    np.savez(tmp_path / "test.npz", **arrays)
    assert run_open_loop("fts", data, stride=4, duration_s=5.0)["regenerated_check"]["mismatched"] == n


def test_bad_inputs_are_one_line_errors(tmp_path):
    with pytest.raises(OpenLoopError, match="not a directory"):
        run_open_loop("fts", tmp_path / "missing")
    with pytest.raises(OpenLoopError, match="meta.json: missing"):
        run_open_loop("fts", tmp_path)
    (tmp_path / "meta.json").write_text(json.dumps({"scenarios": ["merge"], "splits": {}}))
    with pytest.raises(OpenLoopError, match="no test split"):
        run_open_loop("fts", tmp_path)
    with pytest.raises(OpenLoopError, match="unknown planner"):
        run_open_loop("expert", tmp_path)
    with pytest.raises(OpenLoopError, match="stride"):
        run_open_loop("fts", tmp_path, stride=0)
    with pytest.raises(OpenLoopError, match="warmup-steps"):
        run_open_loop("fts", tmp_path, warmup_steps=-1)


@pytest.mark.slow  # trains a checkpoint, three open-loop passes
def test_runner_with_the_diffusion_planner(tmp_path):
    ckpt = tmp_path / "tiny.pt"
    train_tiny_checkpoint(ckpt, epochs=1)
    (tmp_path / "data").mkdir()
    data = _test_dir(tmp_path / "data")
    report = run_open_loop("diffusion-avg", data, checkpoint=ckpt, n_anchors=4, mode="truncated",
                           stride=10, duration_s=5.0)
    assert report["samples"] > 0
    v = report["variant"]
    assert v["checkpoint"] == str(ckpt) and v["n_anchors"] == 4 and v["sampler"] == "truncated"
    assert v["checkpoint_data_hash"] == "synthetic"
    assert report["regenerated_check"] == {"checked": 0, "mismatched": 0}  # no test.npz here
    # one start-noise draw per sample unless told otherwise (the closed-loop default is per episode)
    assert v["noise_per"] == "cycle"
    shared = run_open_loop("diffusion-avg", data, checkpoint=ckpt, n_anchors=4, stride=10, duration_s=5.0,
                           noise_per="episode")
    fresh = run_open_loop("diffusion-avg", data, checkpoint=ckpt, n_anchors=4, stride=10, duration_s=5.0)
    assert shared["variant"]["noise_per"] == "episode" and fresh["variant"]["noise_per"] == "cycle"
    assert shared["l2_m"]["avg"] != fresh["l2_m"]["avg"]
