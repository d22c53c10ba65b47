"""The MOBIL gate of the escape candidates: IDM accelerations and the lane-change decision."""

import numpy as np
import pytest

from services.planner import mobil

LANE = np.stack([np.linspace(-100, 300, 9), np.zeros(9)], axis=1)  # ego lane centreline, +x


def wanted(agents, ego_speed, sides=(-1, 1)):
    pos = np.array([(x, y) for x, y, _ in agents], dtype=float).reshape(-1, 2)
    vel = np.array([(v, 0.0) for _, _, v in agents], dtype=float).reshape(-1, 2)
    return mobil.lane_changes_wanted(pos, vel, LANE, 4.0, ego_speed, 30.0, np.array(sides)).tolist()


def test_idm_acceleration_free_road_jam_distance_and_closing():
    assert mobil.idm_accel(0.0, 30.0, np.inf, 0.0) == pytest.approx(mobil.A_MAX_MPS2)
    assert mobil.idm_accel(30.0, 30.0, np.inf, 0.0) == pytest.approx(0.0)
    assert mobil.idm_accel(0.0, 30.0, mobil.S0_M, 0.0) == pytest.approx(0.0)  # at the jam distance
    # the desired gap grows with the closing speed: a stopped car 40 m ahead at 15 m/s brakes hard
    closing = mobil.idm_accel(15.0, 30.0, 40.0, 0.0)
    following = mobil.idm_accel(15.0, 30.0, 40.0, 15.0)
    assert closing < -2.0 < 0.0 < following


def test_own_lane_acceleration_reads_the_leader_of_the_ego_lane_only():
    pos = np.array([[12.0, 0.0], [6.0, 4.0]])  # a stopped car in the ego's lane, one beside
    vel = np.zeros((2, 2))
    assert mobil.own_lane_accel(pos, vel, LANE, 4.0, 0.5, 30.0) == pytest.approx(
        mobil.idm_accel(0.5, 30.0, 12.0, 0.0))
    assert mobil.own_lane_accel(pos[1:], vel[1:], LANE, 4.0, 0.5, 30.0) == pytest.approx(
        mobil.idm_accel(0.5, 30.0, np.inf, 0.0))


def test_lane_change_wanted_for_a_blocked_lane_with_a_free_neighbour():
    assert wanted([(40.0, 0.0, 0.0)], 15.0) == [True, True]
    assert wanted([(40.0, 0.0, 0.0), (45.0, -4.0, 0.0)], 15.0) == [False, True]  # left blocked too
    assert wanted([(8.0, 0.0, 0.0)], 0.0) == [True, True]  # standing behind it


def test_lane_change_refused_when_the_new_follower_must_brake_or_the_gain_is_small():
    assert wanted([(40.0, 0.0, 0.0), (-6.0, 4.0, 20.0)], 15.0) == [True, False]
    assert wanted([(-3.0, -4.0, 15.0), (40.0, 0.0, 0.0)], 15.0) == [False, True]  # beside the ego
    assert wanted([(70.0, 0.0, 15.0)], 15.0) == [False, False]  # a leader at the ego's speed
    assert wanted([], 25.0) == [False, False]  # free road everywhere


def test_a_lane_change_under_way_needs_only_the_safety_criterion():
    pos = np.array([[70.0, 0.0]])
    vel = np.array([[15.0, 0.0]])  # no incentive: the leader drives at the ego's speed
    args = (pos, vel, LANE, 4.0, 15.0, 30.0, np.array([-1, 1]))
    assert mobil.lane_changes_wanted(*args).tolist() == [False, False]
    assert mobil.lane_changes_wanted(*args, committed_side=1).tolist() == [False, True]
    unsafe = (np.array([[70.0, 0.0], [-6.0, 4.0]]), np.array([[15.0, 0.0], [20.0, 0.0]]), *args[2:])
    assert mobil.lane_changes_wanted(*unsafe, committed_side=1).tolist() == [False, False]


def test_no_lane_change_into_a_lane_that_slows_further_on():
    # right behind a leader pulling away at 14 m/s, the ego at 10.6 m/s gains by IDM in the lane
    # at +4 m beside a car at 17 m/s (highway-5-3.0 seed 1000) ...
    own = [(11.0, 0.0, 13.9), (39.0, 0.0, 14.9)]
    assert wanted(own + [(14.0, 4.0, 17.1)], 10.6, sides=(1,)) == [True]
    # ... but not where that lane slows to 5 m/s 60 m on: its outlook is worse than the ego lane's
    assert wanted(own + [(14.0, 4.0, 17.1), (61.0, 4.0, 5.1)], 10.6, sides=(1,)) == [False]
    # a slow car beyond the outlook does not count, and one no slower than the ego lane's does not either
    beyond = (mobil.OUTLOOK_M + 5.0, 4.0, 0.0)
    assert wanted(own + [(14.0, 4.0, 17.1), beyond], 10.6, sides=(1,)) == [True]
    assert wanted(own + [(14.0, 4.0, 17.1), (61.0, 4.0, 13.0)], 10.6, sides=(1,)) == [True]
    # a lane change under way is finished into it all the same (the safety criterion only)
    pos = np.array([[11.0, 0.0], [14.0, 4.0], [61.0, 4.0]])
    vel = np.array([[13.9, 0.0], [17.1, 0.0], [5.1, 0.0]])
    assert mobil.lane_changes_wanted(pos, vel, LANE, 4.0, 10.6, 30.0, np.array([1]),
                                     committed_side=1).tolist() == [True]
