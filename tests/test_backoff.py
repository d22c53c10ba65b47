"""Back-off: the stopped ego rolls back from a car that reverses into it, where the road behind is free."""

import numpy as np
import pytest

from services.common.contract.scene import AgentState, EgoState, SceneState
from services.planner import backoff
from services.planner.core import FixedTrajectorySet, PlanningCycle
from services.planner.tracker import track
from tests.conftest import agent, make_scene, straight_lanes


def scene(agents: list[AgentState], ego_speed: float = 0.0) -> SceneState:
    """One straight lane along +x, the ego at the origin at ``ego_speed``; agents built with
    ``agent(id, x, speed_mps=...)`` (negative speed: reversing, as highway-env reports it)."""
    return make_scene(EgoState(x_m=0.0, y_m=0.0, heading_rad=0.0, speed_mps=ego_speed), agents,
                      straight_lanes(1, x0_m=-100.0, x1_m=200.0, prefix="a>b#"), step=100,
                      target_x_m=150.0)


def test_backs_off_from_a_reversing_car_at_its_speed():
    plan = backoff.back_off_plan(scene([agent(1, 7.0, speed_mps=-1.0)]))  # 2 m bumper gap, coming at 1 m/s
    assert plan is not None and plan.shape == (6, 2)
    assert np.all(plan[:, 1] == 0.0) and np.all(np.diff(np.r_[0.0, plan[:, 0]]) < 0)  # straight back
    expected = 1.0 + backoff.CLOSE_GAIN_PER_S * (backoff.CLOSE_GAP_M - 2.0)  # short gap: a bit faster
    assert -plan[-1, 0] / 3.0 == pytest.approx(expected)
    fast = backoff.back_off_plan(scene([agent(1, 6.0, speed_mps=-5.0)]))
    assert -fast[-1, 0] / 3.0 == pytest.approx(backoff.MAX_SPEED_MPS)


def test_a_creeping_ego_stops_and_backs_off_too():
    # the car ahead rolls back at 1 m/s, 1.7 m away, while the ego still creeps forwards at 1.5 m/s:
    # waiting for standstill leaves no room to back off in
    cars = [agent(1, 6.7, speed_mps=-1.0)]
    plan = backoff.back_off_plan(scene(cars, ego_speed=1.5))
    assert plan is not None and np.all(plan[:, 0] < 0.0)
    control = track(plan, 1.5, reverse=True)
    assert control.accel_mps2 < -2.0  # brakes to a stop first
    assert backoff.back_off_plan(scene(cars, ego_speed=backoff.STOPPED_MPS + 0.5)) is None


@pytest.mark.parametrize("case", ["moving ego", "car not reversing", "car far", "car in the next lane", "no car"])
def test_no_back_off_without_a_car_reversing_into_the_stopped_ego(case):
    agents, ego_speed = [agent(1, 7.0, speed_mps=-1.0)], 0.0
    if case == "moving ego":
        ego_speed = 3.0
    elif case == "car not reversing":
        agents = [agent(1, 7.0, speed_mps=0.1)]
    elif case == "car far":
        agents = [agent(1, 5.0 + backoff.TRIGGER_GAP_M + 0.5, speed_mps=-1.0)]
    elif case == "car in the next lane":
        agents = [agent(1, 7.0, speed_mps=-1.0, y_m=4.0)]
    elif case == "no car":
        agents = []
    assert backoff.back_off_plan(scene(agents, ego_speed)) is None


def test_backs_off_no_faster_than_the_road_behind_allows():
    ahead = agent(1, 7.0, speed_mps=-1.0)
    free = backoff.back_off_plan(scene([ahead]))
    assert backoff.back_off_plan(scene([ahead, agent(2, -7.2, speed_mps=0.0)])) is None  # 2.2 m behind, standing
    assert backoff.back_off_plan(scene([ahead, agent(2, -12.0, speed_mps=8.0)])) is None  # closing: no room within 1 s
    # 3 m behind, standing: slower, so that it stays 2 m away over the next second
    slower = backoff.back_off_plan(scene([ahead, agent(2, -8.0, speed_mps=0.0)]))
    assert slower is not None and 0.0 > slower[-1, 0] > free[-1, 0]
    assert -slower[0, 0] / 0.5 * backoff.REAR_CHECK_S <= 3.0 - backoff.REAR_GAP_M + 1e-9
    # far enough behind, or rolling back itself: the ego backs off at the full speed
    np.testing.assert_allclose(backoff.back_off_plan(scene([ahead, agent(2, -20.0, speed_mps=0.0)])), free)
    np.testing.assert_allclose(backoff.back_off_plan(scene([ahead, agent(2, -12.0, speed_mps=-1.5)])), free)


def test_tracker_rolls_back_only_for_a_back_off_plan():
    plan = backoff.back_off_plan(scene([agent(1, 7.0, speed_mps=-1.0)]))
    reverse = track(plan, 0.0, reverse=True)
    assert reverse.accel_mps2 < 0.0 and reverse.steering_rad == 0.0
    assert track(plan, 0.0).accel_mps2 >= 0.0  # an ordinary plan never brakes a stopped car
    # while backing off at the plan's speed the command holds it there
    assert track(plan, plan[0, 0] / 0.5, reverse=True).accel_mps2 == pytest.approx(0.0, abs=1e-9)


def test_planning_cycle_executes_the_back_off_and_reports_it():
    cycle = PlanningCycle(FixedTrajectorySet())
    out = cycle.run(scene([agent(1, 7.0, speed_mps=-1.0)]))
    assert out.back_off and not out.fallback and not out.escape
    assert out.plan[-1, 0] < 0.0 and out.control.accel_mps2 < 0.0
    assert out.result.selected < len(out.candidates)  # the scorer's own choice is still reported
    calm = cycle.run(scene([agent(1, 7.0, speed_mps=0.0)]))
    assert not calm.back_off and calm.plan[-1, 0] >= 0.0


def test_plan_message_carries_the_back_off_over_the_wire():
    from services.common.bus import decode, encode
    from services.common.weights import base_weights
    from services.common.contract.plan import PlanMessage
    from services.planner.candidates import selected_kind

    out = PlanningCycle(FixedTrajectorySet()).run(scene([agent(1, 7.0, speed_mps=-1.0)]))
    msg = PlanMessage(step=100, sim_time_s=10.0, candidates=[[tuple(p) for p in c] for c in out.candidates.tolist()],
                      costs=out.result.as_lists(), selected=out.result.selected, weights=base_weights(),
                      style="", cycle_latency_ms=out.latency_ms, planner="fts", back_off=out.back_off)
    back = decode(PlanMessage, *encode(msg))
    assert back.back_off and selected_kind(back) != "fallback"
