import numpy as np
import pytest

from services.planner import fts
from services.planner.tracker import TrackerConfig, track
from tests.conftest import road_ctx


def test_fts_has_eight_candidates_of_six_waypoints_in_ego_frame():
    cands = fts.propose(road_ctx(), speed_mps=25.0)
    assert cands.shape == (8, 6, 2)
    keep = cands[fts.NAMES.index("keep")]
    np.testing.assert_allclose(keep[:, 0], 25.0 * 0.5 * np.arange(1, 7))
    np.testing.assert_allclose(keep[:, 1], 0.0, atol=1e-9)
    brake = cands[fts.NAMES.index("keep_brake")]
    assert np.all(np.diff(brake[:, 0]) >= -1e-9) and brake[-1, 0] < keep[-1, 0]
    # lane changes end towards the neighbouring lanes
    assert cands[fts.NAMES.index("left"), -1, 1] < -3.0
    assert cands[fts.NAMES.index("right"), -1, 1] > 3.0


def test_fts_brake_stops_without_reversing():
    cands = fts.propose(road_ctx(), speed_mps=3.0)
    brake = cands[fts.NAMES.index("keep_brake")]
    assert np.all(np.diff(np.concatenate([[0.0], brake[:, 0]])) >= -1e-9)


def test_start_member_only_near_standstill_with_the_own_lane_open():
    queue_beside = road_ctx(agents=[(8.0, 4.0, 0.0), (18.0, 4.0, 0.0)])  # stopped, in the next lane
    (start,) = fts.start_members(queue_beside, 0.4)
    t = 0.5 * np.arange(1, 7)
    assert start[:, 0] == pytest.approx(0.4 * t + 0.5 * fts.START_ACCEL_MAX_MPS2 * t**2, abs=0.05)
    assert np.abs(start[:, 1]).max() < 1e-6  # keeps its lane
    assert len(fts.start_members(queue_beside, fts.START_BELOW_MPS)) == 0  # moving: none
    blocked = road_ctx(agents=[(9.0, 0.0, 0.0)])  # a car stopped right ahead in the ego's lane
    assert len(fts.start_members(blocked, 0.4)) == 0
    pulling_away = road_ctx(agents=[(14.0, 0.0, 2.0)])  # IDM drives off gently behind it
    (gentle,) = fts.start_members(pulling_away, 0.4)
    assert 0.4 * 3.0 < gentle[-1, 0] < start[-1, 0]


def test_a_stopped_ego_takes_the_start_member_over_plans_that_creep():
    """What the learned set plans from a standstill (0.2-0.9 m/s whatever the road ahead) costs
    more than the start member at base weights, so the base scorer drives off."""
    from services.planner import scorer
    from tests.conftest import straight

    ctx = road_ctx(agents=[(8.0, 4.0, 0.0), (18.0, 4.0, 0.0)], ego_speed=0.4)
    creeping = np.stack([straight(0.2 + 0.1 * k) for k in range(8)])
    candidates = np.concatenate([creeping, fts.start_members(ctx, 0.4)])
    assert scorer.score(candidates, ctx).selected == 8


def test_the_cycle_reports_when_it_takes_the_start_member():
    from services.common.contract.scene import EgoState
    from services.planner.core import PlanningCycle
    from tests.conftest import make_scene, straight, straight_lanes

    class Creeping:
        """Three plans that creep, then the start member (as a learned set near standstill)."""

        name, fallback_count, escape_count, escape_side, start_count = "creeping", 0, 0, 0, 1
        slower_paces_mps2 = ()
        taken = None

        def reset(self):
            pass

        def propose(self, scene, ctx):
            creeping = np.stack([straight(0.2 + 0.1 * k) for k in range(3)])
            return np.concatenate([creeping, fts.start_members(ctx, scene.ego.speed_mps)])

        def observe_selected(self, scene, plan, index=None):
            self.taken = index

    scene = make_scene(ego=EgoState(x_m=0.0, y_m=0.0, heading_rad=0.0, speed_mps=0.4), lanes=straight_lanes(2))
    proposer = Creeping()
    out = PlanningCycle(proposer).run(scene)
    assert out.start and out.result.selected == 3 and proposer.taken == 3
    proposer.start_count = 0  # the same plan, not a start member
    assert not PlanningCycle(proposer).run(scene).start


def test_quintic_lateral_meets_end_conditions():
    t = np.linspace(0, 4, 41)
    l = fts.quintic_lateral(0.5, 0.2, 4.0, 4.0, t)
    assert l[0] == pytest.approx(0.5) and l[-1] == pytest.approx(4.0)
    assert (l[1] - l[0]) / 0.1 == pytest.approx(0.2, abs=0.05)


def test_tracker_feeds_planned_deceleration_forward():
    t = 0.5 * np.arange(1, 7)
    plan = np.stack([20 * t - 0.5 * 3.0 * t**2, np.zeros(6)], -1)  # -3 m/s² from 20 m/s
    ctl = track(plan, speed_mps=20.0)
    assert ctl.accel_mps2 == pytest.approx(-3.0, abs=0.05)
    assert ctl.steering_rad == pytest.approx(0.0, abs=1e-9)


def test_tracker_corrects_speed_error_and_steers_towards_the_plan():
    t = 0.5 * np.arange(1, 7)
    plan = np.stack([20 * t, 0.3 * t**2], -1)  # curving to +y
    ctl = track(plan, speed_mps=18.0, config=TrackerConfig(speed_gain_per_s=1.0))
    assert ctl.accel_mps2 > 1.0
    assert ctl.steering_rad > 0.0


def test_tracker_output_within_action_ranges():
    plan = np.stack([np.zeros(6), 30 * np.arange(1, 7)], -1)
    ctl = track(plan, speed_mps=0.0)
    assert -5.0 <= ctl.accel_mps2 <= 5.0
    assert abs(ctl.steering_rad) <= np.pi / 4 + 1e-9


def test_tracker_rate_limits_jerk_but_never_hard_braking():
    from services.planner.tracker import steering_of_yaw_rate, yaw_rate_of_steering

    t = 0.5 * np.arange(1, 7)
    accelerate = np.stack([20 * t + 0.5 * 2.0 * t**2, np.zeros(6)], -1)  # +2 m/s²
    free = track(accelerate, speed_mps=20.0)
    limited = track(accelerate, speed_mps=20.0, accel_now_mps2=0.0, yaw_rate_now_radps=0.0)
    assert free.accel_mps2 == pytest.approx(2.0, abs=0.05)
    assert limited.accel_mps2 == pytest.approx(0.4)  # 4 m/s³ × 0.1 s from the measured 0
    mild = np.stack([20 * t - 0.5 * 2.0 * t**2, np.zeros(6)], -1)
    assert track(mild, 20.0, accel_now_mps2=1.0).accel_mps2 == pytest.approx(0.6)
    hard = np.stack([20 * t - 0.5 * 6.0 * t**2, np.zeros(6)], -1)  # -6 m/s²: safety, not comfort
    assert track(hard, 20.0, accel_now_mps2=1.0).accel_mps2 == pytest.approx(-6.0, abs=0.1)
    # steering: the implied yaw rate moves at most min(1.8 rad/s², 8 m/s³ / v) × 0.1 s from the
    # measured one: 0.18 rad/s at 2.5 m/s, 0.04 rad/s at 20 m/s (lateral jerk v·ψ̈ = 8 m/s³)
    for v, step in ((2.5, 0.18), (20.0, 0.04)):
        curve = np.stack([v * t, 0.4 * v * t**2], -1)
        wanted = track(curve, v).steering_rad
        got = track(curve, v, yaw_rate_now_radps=0.0).steering_rad
        assert yaw_rate_of_steering(wanted, v, 5.0) > step
        assert yaw_rate_of_steering(got, v, 5.0) == pytest.approx(step)
    assert steering_of_yaw_rate(yaw_rate_of_steering(0.1, 20.0, 5.0), 20.0, 5.0) == pytest.approx(0.1)


def test_tracker_brakes_for_a_plan_that_points_backwards():
    back = np.stack([-0.3 * np.arange(1, 7), np.zeros(6)], -1)  # 0.6 m/s backwards
    assert track(back, speed_mps=0.6).accel_mps2 < -1.0  # stop, do not creep forwards


def test_tracker_caps_acceleration_at_the_comfort_bound():
    t = 0.5 * np.arange(1, 7)
    surge = np.stack([10 * t + 0.5 * 4.0 * t**2, np.zeros(6)], -1)  # +4 m/s² planned
    assert track(surge, speed_mps=10.0).accel_mps2 == pytest.approx(2.0)
    assert track(surge, 10.0, config=TrackerConfig(max_accel_mps2=5.0)).accel_mps2 == pytest.approx(4.0, abs=0.05)


def test_tracker_never_brakes_the_car_into_reverse():
    stand = np.zeros((6, 2))  # a standstill plan (a braking fallback at v = 0)
    # braking at -4 m/s² a moment ago: the jerk limit alone would hold about -3.6 and roll it back
    assert track(stand, speed_mps=0.0, accel_now_mps2=-4.0).accel_mps2 == 0.0
    # nearly stopped: at most the braking that stops it within the 0.1 s control step
    assert track(stand, speed_mps=0.2, accel_now_mps2=-4.0).accel_mps2 == pytest.approx(-2.0)
    back = np.stack([-0.3 * np.arange(1, 7), np.zeros(6)], -1)
    assert track(back, speed_mps=0.0).accel_mps2 == 0.0
    # already rolling backwards: pulled back up towards standstill, within the acceleration cap
    assert track(stand, speed_mps=-1.0, accel_now_mps2=-2.0).accel_mps2 == pytest.approx(2.0)
    # at speed, braking is untouched
    t = 0.5 * np.arange(1, 7)
    hard = np.stack([20 * t - 0.5 * 6.0 * t**2, np.zeros(6)], -1)
    assert track(hard, 20.0).accel_mps2 == pytest.approx(-6.0, abs=0.1)
