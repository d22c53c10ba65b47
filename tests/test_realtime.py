"""Real-time planning pieces (``planner.realtime``): plan shifting, the control from the latest
plan, the stale-plan fault and the sampler degradation; and the planner service in real time."""

import json
import math
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest

from services.common.contract.scene import EgoState
from services.planner import fts
from services.planner import realtime as rt
from services.planner.core import FixedTrajectorySet, PlanningCycle
from services.planner.diffusion.demo import demo_scene
from services.common.keyexprs import PLANNER_CONTROL, PLANNER_PLAN, SIM_EPISODE, SIM_SCENE
from tests.conftest import LOCKSTEP_DEADLINE_S, free_endpoint, make_scene, straight_lanes, wait_until

REPO = Path(__file__).resolve().parents[1]


def _later(scene, dt_s: float, dx_m: float):
    """``scene`` ``dt_s`` later with the ego moved ``dx_m`` along x (same episode)."""
    steps = int(round(dt_s / scene.dt_s))
    ego = msgspec.structs.replace(scene.ego, x_m=scene.ego.x_m + dx_m)
    return msgspec.structs.replace(scene, step=scene.step + steps, sim_time_s=scene.sim_time_s + dt_s, ego=ego)


def test_a_plan_of_this_very_scene_is_tracked_as_the_cycle_tracks_it():
    scene = demo_scene(step=3)
    result = PlanningCycle(FixedTrajectorySet()).run(scene)
    held = rt.HeldPlan.from_cycle(scene, result.plan)
    answer = rt.realtime_control(scene, held)
    assert answer.control == result.control  # bit for bit: no shift, no age
    assert not answer.stale and answer.plan_age_s == 0.0


def test_shift_moves_the_plan_along_its_own_time_and_into_the_new_frame():
    scene = demo_scene(step=0)
    ego = scene.ego
    # 20 m/s along the ego's heading: waypoint k at 10·k m
    plan = np.stack([10.0 * np.arange(1, 7), np.zeros(6)], axis=1)
    held = rt.HeldPlan.from_cycle(scene, plan)
    # 0.2 s later the ego has followed the plan exactly (4 m along its heading)
    later = msgspec.structs.replace(
        scene, step=2, sim_time_s=scene.sim_time_s + 0.2,
        ego=msgspec.structs.replace(ego, x_m=ego.x_m + 4 * math.cos(ego.heading_rad),
                                    y_m=ego.y_m + 4 * math.sin(ego.heading_rad)))
    shifted = rt.shift_plan(held, later)
    assert shifted.shape == (6, 2)
    # the same straight line, still 10 m per 0.5 s, beyond the horizon extended at its velocity
    np.testing.assert_allclose(shifted, plan, atol=1e-9)


#: The stale-plan fallback's deceleration (``fts`` "keep_brake", ``realtime.STALE_PROFILE``), m/s².
STALE_DECEL_MPS2 = -4.0
#: The no-plan-yet fallback's (``fts`` "keep_ease", ``realtime.WAIT_PROFILE``), m/s².
WAIT_DECEL_MPS2 = -1.5


def _profile_accel(name: str) -> float:
    return {profile: accel for profile, _, accel in fts.SAFETY_PROFILES}[name]


def test_no_plan_yet_eases_off_and_a_stale_plan_brakes_both_flagged():
    scene = demo_scene(step=0)
    missing = rt.realtime_control(scene, None)
    assert missing.stale and missing.missing and missing.control.stale_plan
    plan = np.stack([12.5 * np.arange(1, 7), np.zeros(6)], axis=1)  # 25 m/s, the ego's speed
    held = rt.HeldPlan.from_cycle(scene, plan)
    fresh = rt.realtime_control(_later(scene, 0.3, 7.5), held, max_age_s=0.5)
    assert not fresh.stale and fresh.plan_age_s == pytest.approx(0.3)
    assert fresh.control.plan_age_s == pytest.approx(0.3) and not fresh.control.stale_plan
    stale = rt.realtime_control(_later(scene, 0.8, 20.0), held, max_age_s=0.5)
    assert stale.stale and not stale.missing and stale.control.stale_plan
    other_episode = msgspec.structs.replace(_later(scene, 0.1, 2.5), episode_id="another")
    assert rt.realtime_control(other_episode, held).missing  # a plan of another episode is none


def _lane_scene(speed_mps: float, accel_mps2: float, step: int = 0):
    """The ego on the centre of lane 0 of three straight lanes, heading along it."""
    ego = EgoState(x_m=0.0, y_m=0.0, heading_rad=0.0, speed_mps=speed_mps, accel_mps2=accel_mps2)
    return make_scene(ego=ego, lanes=straight_lanes(3, x0_m=-100.0, x1_m=600.0), step=step)


@pytest.mark.parametrize("speed_mps, accel_now_mps2", [(25.0, 0.2), (20.0, 0.0), (12.0, 1.0), (30.0, -1.0)])
def test_a_stale_plan_brakes_at_the_stale_profiles_deceleration_along_the_lane(speed_mps, accel_now_mps2):
    """Absolutely: the stale profile is a brake, and the control commands its deceleration at once
    (the jerk limit does not hold a fault back, whatever the ego's acceleration was), wheels straight."""
    assert _profile_accel(rt.STALE_PROFILE) == STALE_DECEL_MPS2
    scene = _lane_scene(speed_mps, accel_now_mps2)
    t = 0.5 * np.arange(1, 7)
    held = rt.HeldPlan.from_cycle(scene, np.stack([speed_mps * t, np.zeros(6)], axis=1))
    stale = rt.realtime_control(_later(scene, 0.8, 0.8 * speed_mps), held, max_age_s=0.5)
    assert stale.stale and not stale.missing and stale.control.stale_plan
    assert stale.control.accel_mps2 == pytest.approx(STALE_DECEL_MPS2, abs=0.05)
    assert abs(stale.control.steering_rad) < 1e-3
    assert stale.control.plan_age_s == pytest.approx(0.8)


@pytest.mark.parametrize("speed_mps, accel_now_mps2", [(25.0, 0.2), (20.0, -1.5), (8.0, 0.0)])
def test_no_plan_yet_eases_off_along_the_lane_never_harder_than_the_wait_profile(speed_mps, accel_now_mps2):
    """Before the first plan the car eases off (accel < 0) from where it is, at most at the wait
    profile's deceleration (within the jerk limit: no plan yet is not a fault), wheels straight."""
    assert _profile_accel(rt.WAIT_PROFILE) == WAIT_DECEL_MPS2
    waiting = rt.realtime_control(_lane_scene(speed_mps, accel_now_mps2), None)
    assert waiting.missing and waiting.control.stale_plan
    assert WAIT_DECEL_MPS2 - 0.05 <= waiting.control.accel_mps2 < 0.0
    if accel_now_mps2 <= WAIT_DECEL_MPS2:  # already easing off that hard: holds it
        assert waiting.control.accel_mps2 == pytest.approx(WAIT_DECEL_MPS2, abs=0.05)
    assert abs(waiting.control.steering_rad) < 1e-3


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_degrader_steps_down_when_over_budget_and_back_up_when_the_slower_level_would_fit():
    clock = _Clock()
    deg = rt.Degrader(budget_ms=80.0, window=5, dwell_s=1.0, up_fraction=0.7, clock=clock)
    assert deg.name == "ddim-10x8" and not deg.degraded

    def until_change(ms, limit=200):
        """Cycles of ``ms`` every 0.1 s until the level changes: (new setting, cycles fed)."""
        for n in range(1, limit + 1):
            clock.t += 0.1
            change = deg.observe(ms)
            if change is not None:
                return change, n
        return None, limit

    assert until_change(60.0, 50) == (None, 50)  # under budget: stays
    assert until_change(120.0) == (("truncated", 8), 3)  # median of 5 over budget: one level down
    assert deg.degraded and deg.name == "truncated-2x8"
    assert until_change(40.0, 30) == (None, 30)  # DDIM ran 3x slower (120 / 40): 120 ms would not fit
    assert deg.ratio[0] == pytest.approx(3.0)
    assert until_change(15.0) == (("ddim", 8), 3)  # median 15 x 3 = 45 ms <= 0.7 x 80: back up
    # that step up fails at once: down again after the dwell, and the next try waits twice as long
    change, n = until_change(120.0)
    assert change == ("truncated", 8) and n in (10, 11) and deg.up_dwell_s == pytest.approx(2.0)
    change, n = until_change(10.0)  # ratio 12 now: 10 x 12 = 120 ms: stays; 4 x 12 = 48 ms fits
    assert change is None or n > 5
    _, n = until_change(4.0)
    assert [c[1:] for c in deg.changes][-1] == ("truncated-2x8", "ddim-10x8")
    assert clock.t - deg.changes[-2][0] >= 2.0  # not before the doubled wait


def test_degrade_levels_never_add_candidates_or_a_sampler_the_checkpoint_lacks():
    assert rt.degrade_levels("ddim", 8, True) == (("ddim", 8), ("truncated", 8), ("truncated", 4))
    assert rt.degrade_levels("ddim", 8, False) == (("ddim", 8),)
    assert rt.degrade_levels("truncated", 8, True) == (("truncated", 8), ("truncated", 4))
    assert rt.degrade_levels("ddim", 4, True) == (("ddim", 4), ("truncated", 4))


@pytest.mark.slow
def test_realtime_stack_with_diffusion_reports_ages_and_degrades_when_forced(tmp_path):
    """The stack in real time: every step answered, the ages reported, and with a budget no cycle
    can meet the planner steps down to truncated-2 and says so in its plans and the summary."""
    stack = tmp_path / "stack.toml"
    stack.write_text(
        '[[service]]\nname = "planner"\nargs = ["--planner", "diffusion", "--cycle-budget-ms", "0.5"]\n\n'
        '[[service]]\nname = "sim"\nargs = ["--camera-hz", "0"]\n'
    )
    summary = tmp_path / "summary.json"
    endpoint = free_endpoint()
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "up", "--stack", str(stack), "--scenario", "highway-4-2.0",
         "--duration", "6", "--mode", "realtime", "--no-reference", "--zenoh-listen", endpoint,
         "--run-dir", str(tmp_path / "run"), "--summary", str(summary)],
        cwd=REPO, capture_output=True, text=True, timeout=240,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads(summary.read_text())
    episode = report["per_episode"][0]
    assert episode["steps"] == 60
    assert set(episode["control_age_ms"]) == {"p50", "p99"} and episode["control_age_ms"]["p50"] > 0
    # each control follows the plan of an earlier scene, and the one before the first plan is flagged
    assert 0.1 - 1e-6 <= episode["plan_age_s"]["p50"] <= rt.DEFAULT_MAX_PLAN_AGE_S, episode["plan_age_s"]
    assert 1 <= episode["stale_plans"] < episode["steps"]
    samplers = report["samplers"]
    assert "ddim-10x8" in samplers and "truncated-2x8" in samplers, samplers
    assert episode["degraded_plans"] > 0


@pytest.mark.slow
def test_realtime_planner_brakes_on_every_stale_plan_while_degraded(tmp_path):
    """The planner and sim processes in real time, with a budget no cycle meets (the sampler steps
    down) and a plan age bound below one step (every plan is stale by the next scene): every control
    after the first plan brakes at the stale profile's deceleration, flagged, the sim counts each
    one, and the ego slows down accordingly."""
    from services.common import bus as busmod
    from services.common.contract.scene import Control, EpisodeSummary, SceneState
    from services.common.contract.plan import PlanMessage
    from tests.procs import spawn, stop

    endpoint = free_endpoint()
    bus = busmod.open_session(listen=endpoint, connect=[])
    scenes: dict[int, SceneState] = {}
    controls: dict[int, Control] = {}
    plans: list[PlanMessage] = []
    episodes: list[EpisodeSummary] = []
    bus.subscribe(SIM_SCENE, lambda sc: scenes.setdefault(sc.step, sc), maxsize=4096)
    bus.subscribe(PLANNER_CONTROL, lambda c: controls.setdefault(c.step, c), maxsize=4096)
    bus.subscribe(PLANNER_PLAN, plans.append, maxsize=4096)
    bus.subscribe(SIM_EPISODE, episodes.append)
    planner = spawn("planner", endpoint, "--planner", "diffusion", "--mode", "realtime", "--cycle-budget-ms", "0.5",
                    "--max-plan-age-s", "0.05", log_path=tmp_path / "planner.log")
    sim = None
    try:
        assert not bus.wait_alive(["planner"], 120), (tmp_path / "planner.log").read_text()
        sim = spawn("sim", endpoint, "--mode", "realtime", "--scenario", "highway-4-2.0", "--seed", "1000",
                    "--duration", "5", "--camera-hz", "0", log_path=tmp_path / "sim.log")
        assert wait_until(lambda: episodes, 240, poll_s=0.1), (tmp_path / "sim.log").read_text()[-2000:]
    finally:
        if sim is not None:
            stop(sim)
        stop(planner)
        bus.close()
    episode = episodes[0]
    assert any(p.degraded and p.sampler.startswith("truncated") for p in plans), {p.sampler for p in plans}
    assert all(c.stale_plan for c in controls.values())  # before the first plan too (no plan yet)
    assert episode.stale_plans == episode.steps - episode.deadline_misses  # the sim counted every one
    braking = {k: c for k, c in controls.items() if c.plan_age_s > 0.0}  # a plan held, at least a step old
    assert len(braking) >= 30, sorted(controls)
    for k, control in braking.items():
        assert control.plan_age_s >= 0.1 - 1e-6, (k, control)
        if scenes[k].ego.speed_mps > 0.5:  # (at a standstill the command only stops the car)
            assert control.accel_mps2 == pytest.approx(STALE_DECEL_MPS2, abs=0.05), (k, control)
    start, end = scenes[min(braking) + 1], scenes[max(scenes)]
    drop_mps = start.ego.speed_mps - end.ego.speed_mps
    assert drop_mps >= min(0.75 * -STALE_DECEL_MPS2 * (end.sim_time_s - start.sim_time_s), start.ego.speed_mps - 1.0)


@pytest.mark.slow
def test_lockstep_stack_with_diffusion_still_reproduces_the_in_process_run(tmp_path):
    """The real-time machinery must leave lockstep alone: the planner service with the diffusion
    planner (lockstep, the default) drives the same trajectory as the in-process runner."""
    from services.common import bus as busmod
    from services.common.contract.scene import EpisodeSummary, SceneState
    from services.eval.closed_loop import run_episode
    from services.sim.scenarios import get_scenario
    from tests.procs import spawn, stop

    endpoint = free_endpoint()
    duration, seed = 4.0, 1004
    bus = busmod.open_session(listen=endpoint, connect=[])
    scenes: dict[int, SceneState] = {}
    episodes: list[EpisodeSummary] = []
    bus.subscribe(SIM_SCENE, lambda sc: scenes.setdefault(sc.step, sc), maxsize=4096)
    bus.subscribe(SIM_EPISODE, episodes.append)

    planner = spawn("planner", endpoint, "--planner", "diffusion", log_path=tmp_path / "planner.log")
    sim = None
    try:
        assert not bus.wait_alive(["planner"], 120), (tmp_path / "planner.log").read_text()
        sim = spawn("sim", endpoint, "--scenario", "highway-5-2.5", "--seed", str(seed), "--duration",
                    str(duration), "--camera-hz", "0", "--deadline-s", str(LOCKSTEP_DEADLINE_S),
                    log_path=tmp_path / "sim.log")
        assert wait_until(lambda: episodes, 240, poll_s=0.1), (tmp_path / "sim.log").read_text()[-2000:]
        assert episodes[0].deadline_misses == 0
        assert episodes[0].plan_age_s == [0.0] * episodes[0].steps and episodes[0].stale_plans == 0
    finally:
        if sim is not None:
            stop(sim)
        stop(planner)
        bus.close()
    record = run_episode(get_scenario("highway-5-2.5", duration=duration), seed, "diffusion")
    stack_xy = np.array([[scenes[k].ego.x_m, scenes[k].ego.y_m] for k in sorted(scenes)])
    local_xy = np.stack([record.xs, record.ys], axis=1)
    assert stack_xy.shape == local_xy.shape == (int(duration * 10) + 1, 2)
    assert np.abs(stack_xy - local_xy).max() < 1e-6
