"""featurize(): condition arrays from a hand-built SceneState, history reprojection."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.common.contract.scene import AgentState, EgoState, LaneGeometry, SceneState
from services.planner.diffusion.features import (
    AGENT_FEATURES,
    LANE_FEATURES,
    FeatureSpec,
    HistoryPlan,
    featurize,
    reproject_plan,
    shift_plan_in_time,
    stack_features,
)
from tests.conftest import agent, make_scene, straight_lanes

W = 4.0  # lane width


def scene(heading: float = 0.0, lanes: bool = True, agents: list[AgentState] | None = None,
          sim_time_s: float = 10.0) -> SceneState:
    """Three straight lanes W apart, the ego at (100, 4.3) in the middle one, three cars around."""
    if agents is None:
        agents = [agent(7, 130.0, 4.0, 25.0), agent(3, 90.0, 8.0, 20.0, 0.1, length_m=4.5, width_m=1.8),
                  agent(9, 190.0, 4.0, 20.0)]
    ego = EgoState(x_m=100.0, y_m=4.3, heading_rad=heading, speed_mps=20.0, accel_mps2=0.5, yaw_rate_radps=0.02)
    return make_scene(ego, agents, straight_lanes(3, W, prefix="a>b#") if lanes else [], step=100,
                      sim_time_s=sim_time_s, ego_lane=1, target_x_m=400.0, target_y_m=4.0,
                      lane_index=1, lane_count=3)


def test_shapes_dtype_and_determinism():
    spec = FeatureSpec()
    a = featurize(scene())
    b = featurize(scene())
    assert set(a) == set(spec.shapes())
    for key, shape in spec.shapes().items():
        assert a[key].shape == shape, key
        assert a[key].dtype == np.float32
        np.testing.assert_array_equal(a[key], b[key])


def test_agents_nearest_first_in_ego_frame_and_radius():
    f = featurize(scene())["agents"]
    col = {name: i for i, name in enumerate(AGENT_FEATURES)}
    # id 9 is 90 m away (> 80 m): dropped; id 3 (10.8 m) before id 7 (30 m)
    assert f[:, col["present"]].tolist() == [1, 1] + [0] * 10
    np.testing.assert_allclose(f[0, [col["x_m"], col["y_m"]]], [-10.0, 3.7], atol=1e-5)
    np.testing.assert_allclose(f[1, [col["x_m"], col["y_m"]]], [30.0, -0.3], atol=1e-5)
    np.testing.assert_allclose(f[1, [col["vx_mps"], col["vy_mps"]]], [5.0, 0.0], atol=1e-5)  # relative
    np.testing.assert_allclose(f[0, [col["cos_heading"], col["sin_heading"]]],
                               [math.cos(0.1), math.sin(0.1)], atol=1e-6)
    np.testing.assert_allclose(f[0, [col["length_m"], col["width_m"]]], [4.5, 1.8])
    assert not f[2:].any()  # zero padding


def test_rotated_ego_frame():
    # ego heading +90°: a point ahead along world +y appears at ego +x
    agents = [AgentState(id=1, x_m=100.0, y_m=24.3, heading_rad=math.pi / 2, speed_mps=20.0,
                         vx_mps=0.0, vy_mps=20.0)]
    f = featurize(scene(heading=math.pi / 2, agents=agents))
    col = {name: i for i, name in enumerate(AGENT_FEATURES)}
    np.testing.assert_allclose(f["agents"][0, [col["x_m"], col["y_m"]]], [20.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(f["agents"][0, [col["vx_mps"], col["vy_mps"]]], [0.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(f["agents"][0, col["cos_heading"]], 1.0, atol=1e-6)
    np.testing.assert_allclose(f["target_point"], [-0.3, -300.0], atol=1e-3)


def test_lane_context_and_target():
    f = featurize(scene())
    lane = dict(zip(LANE_FEATURES, f["lane"].tolist()))
    assert lane["has_lane"] == 1.0
    assert lane["lateral_offset_m"] == pytest.approx(0.3, abs=1e-5)  # towards higher lane index
    assert (lane["lane_index"], lane["lane_count"]) == (1.0, 3.0)
    assert lane["dist_left_edge_m"] == pytest.approx(1 * W + W / 2 + 0.3, abs=1e-5)
    assert lane["dist_right_edge_m"] == pytest.approx(1 * W + W / 2 - 0.3, abs=1e-5)
    assert (lane["lane_width_m"], lane["speed_limit_mps"]) == (W, 30.0)
    ahead = np.array(FeatureSpec().lane_lookahead_m)
    np.testing.assert_allclose(f["lane_centerline"], np.stack([ahead, np.full(5, -0.3)], 1), atol=1e-4)
    np.testing.assert_allclose(f["target_point"], [300.0, -0.3], atol=1e-4)
    np.testing.assert_allclose(f["kinematics"], [20.0, 0.5, 0.02], atol=1e-6)


def test_centerline_extrapolates_past_the_polyline_end():
    s = scene()
    short = [LaneGeometry.from_points(id=l.id, points=[(0.0, l.centerline[0][1]), (120.0, l.centerline[0][1])],
                          width_m=W, speed_limit_mps=30.0) for l in s.lanes]
    f = featurize(SceneState(**{**{k: getattr(s, k) for k in s.__struct_fields__}, "lanes": short}))
    np.testing.assert_allclose(f["lane_centerline"][:, 0], FeatureSpec().lane_lookahead_m, atol=1e-4)


def _junction_scene(target_y_m: float) -> SceneState:
    """The ego at (100, 0) heading +x on a lane that ends at x = 120, where one lane turns left
    (up to y = +60) and one turns right (down to y = -60); an unrelated lane elsewhere."""
    def lane(id_, pts):
        return LaneGeometry.from_points(id=id_, points=pts, width_m=W, speed_limit_mps=30.0)

    lanes = [lane("a>b#0", [(0.0, 0.0), (120.0, 0.0)]),
             lane("b>l#0", [(120.0, 0.0), (130.0, 10.0), (130.0, 60.0)]),
             lane("b>r#0", [(120.0, 0.0), (130.0, -10.0), (130.0, -60.0)]),
             lane("x>y#0", [(-50.0, 40.0), (50.0, 40.0)])]
    ego = EgoState(x_m=100.0, y_m=0.0, heading_rad=0.0, speed_mps=10.0)
    return make_scene(ego, [], lanes, ego_lane=0, target_x_m=130.0, target_y_m=target_y_m)


def test_centerline_follows_the_route_past_the_lane_end_towards_the_target():
    left, right = _junction_scene(60.0), _junction_scene(-60.0)
    ahead_left = featurize(left)["lane_centerline"]  # ego frame: +y is to the ego's left
    ahead_right = featurize(right)["lane_centerline"]
    np.testing.assert_allclose(ahead_left[:2], [[5.0, 0.0], [15.0, 0.0]], atol=1e-4)  # still on its lane
    # 20 m to the end, then along the lane it joins: 10 m up its diagonal, then up its straight part
    np.testing.assert_allclose(ahead_left[2:], [[27.071, 7.071], [30.0, 25.858], [30.0, 55.858]], atol=1e-3)
    np.testing.assert_allclose(ahead_right[:, 1], -ahead_left[:, 1], atol=1e-4)
    straight_on = featurize(left, spec=FeatureSpec(lane_route=False))["lane_centerline"]
    np.testing.assert_allclose(straight_on[:, 0], FeatureSpec().lane_lookahead_m, atol=1e-4)
    np.testing.assert_allclose(straight_on[:, 1], 0.0, atol=1e-4)


def test_no_lanes_is_graceful():
    f = featurize(scene(lanes=False, agents=[]))
    lane = dict(zip(LANE_FEATURES, f["lane"].tolist()))
    assert lane["has_lane"] == 0.0 and lane["lateral_offset_m"] == 0.0
    assert (lane["lane_index"], lane["lane_count"]) == (1.0, 3.0)
    assert not f["lane_centerline"].any() and not f["agents"].any()
    assert f["lane_centerline"].shape == FeatureSpec().shapes()["lane_centerline"]


# ----------------------------------------------------------------------------- history
def straight(speed: float) -> np.ndarray:
    return np.stack([speed * 0.5 * np.arange(1, 7), np.zeros(6)], axis=1)


def test_reproject_identity_translation_rotation():
    plan = straight(10.0)
    np.testing.assert_allclose(reproject_plan(plan, (5, 5, 0.3), (5, 5, 0.3)), plan, atol=1e-9)
    # moved 5 m ahead, same heading: the plan is 5 m closer
    np.testing.assert_allclose(reproject_plan(plan, (0, 0, 0), (5, 0, 0)), plan - [5, 0], atol=1e-9)
    # same position, the new frame turned +90°: "ahead" becomes the new frame's -y
    out = reproject_plan(plan, (0, 0, 0), (0, 0, math.pi / 2))
    np.testing.assert_allclose(out, np.stack([np.zeros(6), -plan[:, 0]], 1), atol=1e-9)


def test_time_shift_interpolates_and_extrapolates():
    plan = straight(10.0)  # 5 m per 0.5 s
    np.testing.assert_allclose(shift_plan_in_time(plan, 0.5, 0.5), plan + [5, 0], atol=1e-9)
    np.testing.assert_allclose(shift_plan_in_time(plan, 0.1, 0.5), plan + [1, 0], atol=1e-9)
    np.testing.assert_allclose(shift_plan_in_time(plan, 0.0, 0.5), plan)


def test_previous_plan_matches_current_plan_after_reprojection_and_shift():
    # constant 10 m/s straight ahead: the plan made 0.1 s ago, 1 m back, equals today's plan
    plan = straight(10.0)
    prev = HistoryPlan(plan, pose=(99.0, 4.3, 0.0), sim_time_s=9.9)
    f = featurize(scene(), history=[prev, None])
    np.testing.assert_allclose(f["history"][0], plan, atol=1e-4)
    assert f["history_mask"].tolist() == [1.0, 0.0]
    assert not f["history"][1].any()
    no_shift = featurize(scene(), history=[prev], time_shift=False)
    np.testing.assert_allclose(no_shift["history"][0], plan - [1, 0], atol=1e-4)


def test_history_extra_entries_ignored_and_bad_shape_rejected():
    plans = [HistoryPlan(straight(10.0), (100.0, 4.3, 0.0)) for _ in range(3)]
    assert featurize(scene(), history=plans)["history_mask"].tolist() == [1.0, 1.0]
    with pytest.raises(ValueError, match="history\\[0\\]"):
        featurize(scene(), history=[HistoryPlan(np.zeros((5, 2)), (0, 0, 0))])


def test_stack_features():
    batch = stack_features([featurize(scene()), featurize(scene(lanes=False))])
    assert batch["agents"].shape == (2, 12, 9) and batch["lane"][1, 0] == 0.0
