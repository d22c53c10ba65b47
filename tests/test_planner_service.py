"""The planner service in-process, on a loopback bus pair: lockstep equals the in-process run, and in
real time a stalled planning worker makes the controls brake on the stale plan and recover after it.

The test plays the sim itself (publishes each scene, takes its control), so nothing here waits on
the wall clock: each step waits for its own control, up to a deadline no machine's speed reaches.
"""

from __future__ import annotations

import contextlib
import sys
import threading
from collections.abc import Iterator

import numpy as np
import pytest

from services.common.contract.scene import Control, EgoState, SceneState
from services.common.contract.plan import PlanMessage
from services.eval.closed_loop import run_episode
from services.planner.core import FixedTrajectorySet, PlanningCycle, make_proposer
from services.planner.service import PlannerService
from services.planner.style_gate import DEFAULT_TTL_S
from services.sim.adapter import HighwaySim
from services.sim.scenarios import get_scenario
from services.common.keyexprs import PLANNER_CONTROL, PLANNER_PLAN, SIM_SCENE
from tests.conftest import LOCKSTEP_DEADLINE_S, bus_pair, make_scene, straight_lanes, wait_until

VEHICLE = "svc"
#: The stale-plan fallback's deceleration (``fts`` "keep_brake", ``realtime.STALE_PROFILE``), m/s².
STALE_DECEL_MPS2 = -4.0


@contextlib.contextmanager
def running(service: PlannerService) -> Iterator[PlannerService]:
    """``service.run()`` on a thread of its own; stopped and joined after (and the interpreter's
    switch interval, which the real-time mode lowers, put back)."""
    interval = sys.getswitchinterval()
    thread = threading.Thread(target=service.run, name="planner-service", daemon=True)
    thread.start()
    try:
        yield service
    finally:
        service.stop.set()
        thread.join(10.0)
        sys.setswitchinterval(interval)
    assert not thread.is_alive(), "the planner service did not stop"


def next_control(controls, step: int) -> Control:
    """The control answering ``step``; any other step's control is a fault, not a late answer."""
    control = controls.get(timeout_s=LOCKSTEP_DEADLINE_S)
    assert control is not None, f"no control for step {step} within {LOCKSTEP_DEADLINE_S:.0f} s"
    assert control.step == step, f"scene {step} was answered with the control of step {control.step}"
    return control


# ----------------------------------------------------------------------------- lockstep
def test_lockstep_service_drives_the_in_process_trajectory(endpoint: str) -> None:
    """The bus changes nothing: 2 s of highway-5-2.5 through the service equal ``run_episode``'s."""
    scenario, seed = get_scenario("highway-5-2.5", duration=2.0), 1004
    with bus_pair(endpoint, VEHICLE) as (sim_bus, planner_bus):
        controls = sim_bus.queue(PLANNER_CONTROL)
        scene_pub = sim_bus.publisher(SIM_SCENE)
        service = PlannerService(planner_bus, PlanningCycle(make_proposer("fts")), "fts", DEFAULT_TTL_S)
        wait_until(lambda: scene_pub.matched and service.control_pub.matched, 10.0,
                   what="the scene and control subscriptions")
        sim = HighwaySim(scenario, seed)
        xy = []
        with running(service):
            try:
                scene = sim.reset()
                while True:
                    xy.append((scene.ego.x_m, scene.ego.y_m))
                    if sim.done:
                        break
                    scene_pub.put(scene)
                    scene = sim.step(next_control(controls, scene.step))
            finally:
                sim.close()
        assert service.cycles == len(xy) - 1 and controls.drain() == []  # one answer a step
    record = run_episode(scenario, seed, "fts")
    local = np.stack([record.xs, record.ys], axis=1)
    assert np.array(xy).shape == local.shape == (21, 2)
    assert np.abs(np.array(xy) - local).max() < 1e-9


# ----------------------------------------------------------------------------- real time
class StallingFTS(FixedTrajectorySet):
    """FTS whose ``propose`` waits while ``go`` is clear: a planning worker that stalls."""

    def __init__(self) -> None:
        self.go = threading.Event()
        self.go.set()
        self.entered: list[int] = []  # the step of every scene a cycle started on

    def propose(self, scene, ctx):
        self.entered.append(scene.step)
        self.go.wait(60.0)
        return super().propose(scene, ctx)


def road_scene(step: int) -> SceneState:
    """Step ``step`` of a car at 20 m/s on lane 0 of three straight lanes, nobody else."""
    ego = EgoState(x_m=2.0 * step, y_m=0.0, heading_rad=0.0, speed_mps=20.0)
    return make_scene(ego=ego, lanes=straight_lanes(3, x0_m=-100.0, x1_m=600.0), step=step)


def test_realtime_controls_brake_on_a_stale_plan_and_recover_when_planning_resumes(endpoint: str) -> None:
    """The worker stalls after planning scene 0: the controls follow that plan while it is at most
    ``max_plan_age_s`` old, then brake along the lane at the stale profile's deceleration, flagged;
    once the worker goes on they follow its new plan again."""
    proposer = StallingFTS()
    with bus_pair(endpoint, VEHICLE) as (sim_bus, planner_bus):
        controls = sim_bus.queue(PLANNER_CONTROL)
        plans = sim_bus.queue(PLANNER_PLAN)
        scene_pub = sim_bus.publisher(SIM_SCENE)
        service = PlannerService(planner_bus, PlanningCycle(proposer), "fts", DEFAULT_TTL_S, mode="realtime",
                                 max_plan_age_s=0.5)
        wait_until(lambda: scene_pub.matched and service.control_pub.matched and service.plan_pub.matched,
                   10.0, what="the scene, control and plan subscriptions")

        def answer(step: int) -> Control:
            scene_pub.put(road_scene(step))
            return next_control(controls, step)

        def plan_of(step: int) -> PlanMessage:
            while (plan := plans.get(timeout_s=LOCKSTEP_DEADLINE_S)) is not None:
                if plan.step == step:
                    return plan
            raise AssertionError(f"no plan of step {step} within {LOCKSTEP_DEADLINE_S:.0f} s")

        try:
            with running(service):
                first = answer(0)  # no plan yet: easing off, flagged
                assert first.stale_plan and first.accel_mps2 < 0.0
                plan_of(0)
                proposer.go.clear()
                fresh = answer(1)
                assert not fresh.stale_plan and fresh.plan_age_s == pytest.approx(0.1)
                wait_until(lambda: proposer.entered[-1:] == [1], 10.0, what="the worker to stall on scene 1")
                held = {k: answer(k) for k in range(2, 10)}  # the plan of scene 0 ages, 0.2 .. 0.9 s
                for k, control in held.items():
                    assert control.plan_age_s == pytest.approx(k / 10)
                    if k / 10 <= 0.5:
                        assert not control.stale_plan and control.accel_mps2 > -1.0, (k, control)
                    else:
                        assert control.stale_plan, (k, control)
                        assert control.accel_mps2 == pytest.approx(STALE_DECEL_MPS2, abs=0.05), (k, control)
                        assert abs(control.steering_rad) < 1e-3, (k, control)
                stale = 1 + sum(c.stale_plan for c in held.values())  # counted just after each control goes out
                wait_until(lambda: service.stale_controls == stale, 10.0, what=f"{stale} stale controls counted")
                proposer.go.set()  # the worker finishes scene 1, then plans the newest one, scene 9
                assert plan_of(1).step == 1 and plan_of(9).step == 9
                recovered = answer(10)
                assert not recovered.stale_plan and recovered.plan_age_s == pytest.approx(0.1)
                assert recovered.accel_mps2 > -1.0
        finally:
            proposer.go.set()
