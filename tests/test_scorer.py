"""Each DATS cost on hand-built trajectories; each test fails if its formula changes."""

import numpy as np
import pytest

from services.common import geometry as geo
from services.common.contract.scene import AgentState, EgoState, LaneGeometry, SceneState
from services.common.weights import BASE_WEIGHTS
from services.planner import context
from services.planner import collision
from services.planner import prediction
from services.planner import scorer
from tests.conftest import agent, make_scene, road_ctx, straight, straight_lanes

DT = 0.5
T = DT * np.arange(1, 7)


def test_constant_speed_straight_line_has_zero_jerk_and_centripetal_cost():
    pts = straight(25.0)[None]
    assert scorer.c_lon(pts)[0] == pytest.approx(0.0, abs=1e-9)
    assert scorer.c_cent(pts)[0] == pytest.approx(0.0, abs=1e-9)
    assert scorer.c_lat(pts, road_ctx().reference)[0] == pytest.approx(0.0, abs=1e-9)


def test_c_lon_is_ratio_of_squared_to_absolute_normalised_jerk():
    # speeds per segment: 10, 10, 12.5, 10, 10, 10 → one bump in v → jerk samples
    v = np.array([10, 10, 12.5, 10, 10, 10.0])
    x = np.cumsum(v * DT)
    pts = np.stack([x, np.zeros(6)], -1)[None]
    a = np.diff(v) / DT
    j = np.diff(a) / DT / 5.0
    expected = (j**2).sum() / (np.abs(j).sum() + scorer.EPS)
    assert scorer.c_lon(pts)[0] == pytest.approx(expected, rel=1e-6)
    assert expected > 0


def test_c_cent_on_a_circle_equals_v_squared_over_r():
    r, v = 50.0, 10.0
    t = DT * np.arange(0, 7)
    ang = v * t / r
    pts = np.stack([r * np.sin(ang), r * (1 - np.cos(ang))], -1)[1:][None]
    # central differences on a circle slightly underestimate v²/r; within 3 %
    assert scorer.c_cent(pts)[0] * scorer.A_LAT_MAX_MPS2 == pytest.approx(v**2 / r, rel=0.03)


def test_c_lat_is_lateral_acceleration_in_frenet_frame():
    y = 0.5 * 1.0 * T**2  # constant 1 m/s² lateral acceleration
    pts = np.stack([20 * T, y], -1)[None]
    assert scorer.c_lat(pts, road_ctx().reference)[0] * scorer.A_LAT_MAX_MPS2 == pytest.approx(1.0, rel=1e-6)


def test_c_dis_is_endpoint_distance_over_one_second_at_vmax():
    ctx = road_ctx(target=(90.0, 0.0))
    pts = straight(20.0)[None]  # ends at 60 m → 30 m short
    assert scorer.c_dis(pts, ctx.target, 30.0)[0] == pytest.approx(30.0 / 30.0)
    assert scorer.c_dis(straight(30.0)[None], ctx.target, 30.0)[0] == pytest.approx(0.0)


def test_c_dev_zero_towards_target_and_positive_when_veering():
    ctx = road_ctx(target=(90.0, 0.0))
    assert scorer.c_dev(straight(25.0)[None], ctx.target)[0] == pytest.approx(0.0, abs=1e-9)
    veer = np.stack([10 * T, 10 * T], -1)[None]  # 45° off a target straight ahead
    dev = scorer.c_dev(veer, ctx.target)[0]
    assert 0.05 < dev < 0.5


def test_c_speed_aggressive_branch_penalises_slow_plans_only():
    slow, fast = straight(10.0)[None], straight(35.0)[None]
    assert scorer.c_speed(slow, "aggressive", 20, 30)[0] == pytest.approx((20 - 10) / 20)
    assert scorer.c_speed(fast, "aggressive", 20, 30)[0] == 0.0


def test_c_speed_conservative_branch_penalises_fast_plans_only():
    slow, fast = straight(10.0)[None], straight(36.0)[None]
    assert scorer.c_speed(fast, "conservative", 20, 30)[0] == pytest.approx((36 - 30) / 30)
    assert scorer.c_speed(slow, "conservative", 20, 30)[0] == 0.0
    assert scorer.c_speed(fast, None, 20, 30)[0] == 0.0
    with pytest.raises(ValueError):
        scorer.c_speed(fast, "sporty", 20, 30)


def test_path_through_stopped_car_collides():
    ctx = road_ctx(agents=[(30.0, 0.0, 0.0)])
    check = collision.collision_check(straight(20.0)[None], ctx)
    assert check.c_coll[0] == 1.0
    assert check.contact.any()
    # the same car one lane over does not collide
    ctx2 = road_ctx(agents=[(30.0, 4.0, 0.0)])
    assert collision.collision_check(straight(20.0)[None], ctx2).c_coll[0] == 0.0


def test_leaving_the_road_collides():
    ctx = road_ctx(lanes=(0.0,))
    off = np.stack([20 * T, 1.2 * T**2], -1)[None]  # drifts 43 m sideways
    check = collision.collision_check(off, ctx)
    assert check.c_coll[0] == 1.0 and check.offroad.any()
    assert collision.collision_check(straight(20.0)[None], ctx).c_coll[0] == 0.0


def test_outer_road_edge_keeps_a_margin_but_shared_lane_edges_do_not():
    ctx = road_ctx(lanes=(0.0, 4.0))  # two lanes: outer edges at y = -2 and y = 6, shared at 2
    ys = [0.0, -1.6, -1.8, -2.1, 2.0, 1.9, 5.8]
    check = collision.collision_check(np.stack([straight(20.0, y=y) for y in ys]), ctx)
    edge, off = check.edge_hit.all(axis=1), check.offroad.all(axis=1)
    assert list(edge) == [False, False, True, False, False, False, True]
    assert list(off) == [False, False, False, True, False, False, False]
    assert list(check.c_coll) == [0, 0, 1, 1, 0, 0, 1]
    # the margin is soft: a candidate inside it beats one off the road when both collide
    assert np.isinf(check.first_contact_s()[2]) and check.first_contact_s()[3] == DT


def test_a_plan_that_reverses_violates_but_standstill_jitter_does_not():
    rng = np.random.default_rng(0)
    back = np.stack([np.array([0.4, 0.2, -0.3, -0.9, -1.6, -2.2]), np.zeros(6)], -1)  # creeps, then backs up
    jitter = rng.uniform(-0.1, 0.1, (6, 2))  # a standing plan's scatter: steps < 0.25 m
    turn = np.stack([10 * np.sin(T / 3), 10 * (1 - np.cos(T / 3))], -1)  # a 10 m-radius arc, 3.3 m/s
    rev = collision.reversing(np.stack([back, jitter, straight(20.0), turn, straight(0.0)]))
    assert rev[0].tolist() == [False, False, True, True, True, True]  # from the first backward step
    assert not rev[1:].any()
    # behind a stopped car: backing up would keep clear of it and cost less, but it is not chosen
    ctx = road_ctx(agents=[(7.6, 0.0, 0.0)], target=(-10.0, 0.0))
    result = scorer.score(np.stack([back, straight(0.0)]), ctx)
    assert result.costs["c_coll"].tolist() == [1.0, 0.0]
    assert result.selected == 1


def test_a_sideways_step_at_standstill_is_out_of_reach_but_a_lane_change_at_speed_is_not():
    from services.planner import fts

    # FTS's lane change keeps its 4 s lateral profile at any speed: at 0.1 m/s it slides sideways
    ctx = road_ctx()
    slow_change, fast_change = (fts.propose(ctx, v, profiles=(("right", 1, 0.0),))[0] for v in (0.1, 15.0))
    arc = np.stack([5.2 * np.sin(T / 2), 5.2 * (1 - np.cos(T / 2))], -1)  # just wider than the circle
    tight = np.stack([4.0 * np.sin(T / 2), 4.0 * (1 - np.cos(T / 2))], -1)  # a 4 m radius, 2 m/s
    scatter = np.random.default_rng(1).uniform(-0.15, 0.15, (6, 2))  # standing plan's jitter
    inside = collision.inside_turning_circle(np.stack([slow_change, fast_change, arc, tight, scatter, straight(0.0)]))
    assert inside[0].any() and not inside[0][0]  # from the waypoint that leaves the circle's reach
    assert inside[0].tolist() == np.logical_or.accumulate(inside[0]).tolist()
    assert inside[3].any()
    assert not inside[[1, 2, 4, 5]].any()
    # stopped 5.2 m behind a stopped car both violate the margin; the slide counts like a contact,
    # so standing still is chosen
    ctx = road_ctx(agents=[(5.2, 0.0, 0.0)])
    result = scorer.score(np.stack([slow_change, straight(0.0)]), ctx)
    assert result.selected == 1
    assert bool(collision.collision_check(slow_change[None], road_ctx()).violations.any())


def test_fallback_candidates_win_only_when_every_own_candidate_collides():
    ctx = road_ctx(agents=[(30.0, 0.0, 0.0)])  # a stopped car 30 m ahead in the ego lane
    brake = straight(10.0, accel=-3.3)  # stops within ~15 m
    smooth_left = straight(20.0, y=-4.0)  # next lane, free
    # the brake is cheaper than the free own candidate, but a fallback: the own one wins
    pts = np.stack([straight(20.0), smooth_left, brake])
    plain = scorer.score(pts, ctx)
    withfb = scorer.score(pts, ctx, fallback_count=1)
    assert plain.selected == 2 and withfb.selected == 1 and plain.costs["c_coll"][1] == 0
    # every own candidate collides: the free fallback wins
    assert scorer.score(np.stack([straight(20.0), straight(22.0), brake]), ctx, fallback_count=1).selected == 2
    with pytest.raises(ValueError, match="fallback_count"):
        scorer.score(pts, ctx, fallback_count=3)


def lane_change(speed: float, y_end: float, duration: float = 3.0) -> np.ndarray:
    """Straight at ``speed`` with a quintic lateral move to ``y_end`` over ``duration`` s."""
    tau = np.minimum(T / duration, 1.0)
    return np.stack([speed * T, y_end * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)], axis=-1)


def test_escape_replaces_the_choice_only_where_mobil_wants_its_lane_change():
    # a stopped car 60 m ahead in the ego lane; the ego at 15 m/s; the lane at y = -4 is free
    blocked = [(60.0, 0.0, 0.0)]
    ease = straight(15.0, accel=-1.5)  # own: easing off, collision-free
    left, right = lane_change(15.0, -4.0), lane_change(15.0, 4.0)
    pts = np.stack([ease, left, right])
    ctx = road_ctx(agents=blocked, ego_speed=15.0)
    assert scorer.score(pts, ctx).costs["c_coll"].tolist() == [0.0, 0.0, 0.0]
    assert scorer.score(pts[:1], ctx).selected == 0
    assert scorer.escapes_wanted(pts[1:], ctx).tolist() == [True, True]
    assert scorer.score(pts, ctx, escape_count=2).selected in (1, 2)
    # a car 8 m behind in the right lane at 20 m/s would have to brake hard: left only
    ctx = road_ctx(agents=blocked + [(-8.0, 4.0, 20.0)], ego_speed=15.0)
    assert scorer.escapes_wanted(pts[1:], ctx).tolist() == [True, False]
    # the own lane's leader far ahead at the ego's speed: no gain worth a lane change
    ctx = road_ctx(agents=[(80.0, 0.0, 15.0)], ego_speed=15.0)
    assert scorer.escapes_wanted(pts[1:], ctx).tolist() == [False, False]
    assert scorer.score(pts, ctx, escape_count=2).selected == 0
    # wanted but colliding (a car beside the ego in the left lane): not taken
    ctx = road_ctx(agents=blocked + [(20.0, -4.0, 15.0)], ego_speed=15.0)
    result = scorer.score(pts[:2], ctx, escape_count=1)
    assert result.costs["c_coll"][1] == 1.0 and result.selected == 0


def test_an_own_lane_change_is_kept_over_the_escapes():
    # the same blocked lane; the learned set already holds a free change into the left lane, a
    # little slower than the escape profile (the escape would be cheaper): it stays chosen
    blocked = [(60.0, 0.0, 0.0)]
    ctx = road_ctx(agents=blocked, ego_speed=15.0)
    own_left = lane_change(14.0, -4.0, duration=2.0)
    escapes = np.stack([lane_change(15.0, -4.0), lane_change(15.0, 4.0)])
    pts = np.concatenate([own_left[None], escapes])
    result = scorer.score(pts, ctx, escape_count=2)
    assert result.costs["c_coll"].tolist() == [0.0, 0.0, 0.0] and result.total[0] > result.total[1:].min()
    assert scorer.escapes_wanted(escapes, ctx).tolist() == [True, True]
    assert result.selected == 0
    # an escape under way to that side (the proposer's escape_side) is finished as an escape
    assert scorer.score(pts, ctx, escape_count=2, escape_side=-1).selected in (1, 2)
    # a learned plan that only edges towards the line (1.5 m of a 4 m lane) still counts as staying
    edging = lane_change(15.0, -1.5)
    assert scorer.score(np.concatenate([edging[None], escapes]), ctx, escape_count=2).selected in (1, 2)


def test_no_escape_into_a_lane_that_ends_or_is_not_there():
    ctx = road_ctx(agents=[(60.0, 0.0, 0.0)], ego_speed=15.0)
    pts = np.stack([lane_change(15.0, -4.0), lane_change(15.0, 4.0)])
    assert scorer.escapes_wanted(pts, ctx).tolist() == [True, True]
    assert scorer.lane_goes_on(ctx, -1) and scorer.lane_goes_on(ctx, 1)
    # the lane at +4 m ends 35 m ahead (a merge ramp): 4 s at 15 m/s is 60 m
    ramp = np.stack([np.linspace(-50.0, 35.0, 20), np.full(20, 4.0)], -1)
    ctx.lanes = [ctx.lanes[0], ctx.lanes[1], ramp]
    assert scorer.escapes_wanted(pts, ctx).tolist() == [True, False]
    # the ego's own lane ends 35 m ahead: leaving it needs no gain (a leader at its speed), only safety
    ctx = road_ctx(agents=[(80.0, 0.0, 15.0)], ego_speed=15.0)
    assert scorer.escapes_wanted(pts, ctx).tolist() == [False, False]
    ctx.lanes = [ctx.lanes[0], np.stack([np.linspace(-50.0, 35.0, 20), np.zeros(20)], -1), ctx.lanes[2]]
    assert not scorer.lane_goes_on(ctx, 0) and scorer.escapes_wanted(pts, ctx).tolist() == [True, True]
    # no lane at -4 m at all
    ctx = road_ctx(agents=[(60.0, 0.0, 0.0)], lanes=(0.0, 4.0), ego_speed=15.0)
    assert scorer.escapes_wanted(pts, ctx).tolist() == [False, True]


def test_escapes_sit_between_own_candidates_and_fallbacks():
    ctx = road_ctx(agents=[(60.0, 0.0, 0.0)], ego_speed=15.0)
    brake = straight(15.0, accel=-4.0)
    into_car = straight(15.0)  # every own candidate collides
    pts = np.stack([into_car, lane_change(15.0, -4.0), brake])
    # the escape is free and wanted: it wins over the braking fallback
    assert scorer.score(pts, ctx, fallback_count=1, escape_count=1).selected == 1
    # not wanted (a fast car close behind in that lane): the fallback, although the escape is free
    ctx = road_ctx(agents=[(60.0, 0.0, 0.0), (-30.0, -4.0, 20.0)], ego_speed=15.0)
    result = scorer.score(pts, ctx, fallback_count=1, escape_count=1)
    assert result.costs["c_coll"][1] == 0.0 and result.selected == 2
    with pytest.raises(ValueError, match="escape_count"):
        scorer.score(pts, ctx, fallback_count=1, escape_count=2)


def test_speed_dependent_margin_flags_closing_leader_before_contact():
    # leader 25 m ahead (centre to centre) at 15 m/s; ego holds 25 m/s: bare contact only
    # after ~1.5 s, but the time-gap margin flags it at the first waypoint
    ctx = road_ctx(agents=[(25.0, 0.0, 15.0)])
    check = collision.collision_check(straight(25.0)[None], ctx)
    assert check.margin_hit[0, 0]
    assert collision.collision_check(straight(12.0)[None], ctx).c_coll[0] == 0.0


def _lane_change(speed: float = 15.0, lateral_m: float = -4.0) -> np.ndarray:
    """Into the next lane (y = lateral_m) within the first second, then straight on."""
    x = speed * T
    y = lateral_m * np.clip(T / 1.0, 0.0, 1.0)
    return np.stack([x, y], axis=-1)


def test_margin_gap_runs_along_the_lane_during_a_lane_change():
    # a car two lanes to the left, 12 m ahead, as fast as the ego: the lane change to the first
    # left lane never comes near it. Along the plan's heading (-0.26 rad at the first waypoint)
    # the 17 m gap would reach y = -6.2 and flag it; along the lane it does not.
    ctx = road_ctx(agents=[(12.0, -8.0, 15.0)], lanes=(-8.0, -4.0, 0.0))
    plan = _lane_change()[None]
    assert not collision.collision_check(plan, ctx).margin_hit.any()
    poses = collision._ego_poses(*collision._segments(plan), DT)
    along_plan = collision._boxes(plan, poses, 5.0, 2.0, True)[:, None]
    agents = scorer.geo.box_corners(ctx.agents_future, np.zeros((1, 6)), np.full((1, 6), 5.0), np.full((1, 6), 2.0))[None]
    assert scorer.geo.boxes_overlap(along_plan, agents).any()  # the old box did flag it
    # a slower car in the target lane ahead is still inside the gap
    ctx = road_ctx(agents=[(20.0, -4.0, 10.0)], lanes=(-8.0, -4.0, 0.0))
    assert collision.collision_check(plan, ctx).margin_hit[0, 1:].any()


def test_shared_frenet_projection_gives_the_same_check():
    ctx = road_ctx(agents=[(20.0, -4.0, 10.0), (30.0, 0.0, 12.0)], lanes=(-8.0, -4.0, 0.0))
    plans = np.stack([_lane_change(), straight(15.0), straight(20.0, -2.0)])
    a = collision.collision_check(plans, ctx)
    b = collision.collision_check(plans, ctx, frenet_sl=scorer.frenet(plans, ctx.reference))
    assert all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("margin_hit", "contact", "edge_hit"))
    assert scorer.c_lat(plans, ctx.reference) == pytest.approx(scorer.c_lat(plans, ctx.reference, frenet_sl=scorer.frenet(plans, ctx.reference)))


def test_margin_box_contains_the_bare_box_at_any_heading():
    rng = np.random.default_rng(0)
    points = rng.normal(0.0, 10.0, (50, 6, 2)) + np.array([30.0, 0.0])
    poses = collision._ego_poses(*collision._segments(points), DT)
    lane_heading = rng.uniform(-1.0, 1.0, (50, 6))
    margin = collision._margin_boxes(points, poses, 5.0, 2.0, lane_heading)  # (50, 6, 4, 2)
    bare = collision._boxes(points, poses, 5.0, 2.0, False)
    # every bare corner lies inside its margin box (half-plane test against the box's edges)
    for n in range(50):
        for t in range(6):
            box = margin[n, t]
            for corner in bare[n, t]:
                edges = np.roll(box, -1, axis=0) - box
                rel = corner - box
                cross = edges[:, 0] * rel[:, 1] - edges[:, 1] * rel[:, 0]
                assert (cross >= -1e-6).all() or (cross <= 1e-6).all()


def test_agent_prediction_ends_a_lane_change_in_the_next_lane():
    lanes = [np.stack([np.linspace(-50, 200, 60), np.full(60, y)], -1) for y in (-4.0, 0.0, 4.0)]
    times = T
    # changing from y = 4 towards the ego lane at 3 m/s sideways: stops at y = 0, not at y = -14
    fut = prediction.predict_agents(np.array([[20.0, 3.5]]), np.array([[15.0, -3.0]]), lanes, times)
    assert fut[0, -1] == pytest.approx([20.0 + 15.0 * 3.0, 0.0])
    assert fut[0, 0, 1] == pytest.approx(2.0)  # sideways at its measured speed until then
    # leaving its lane (just started at y = 0.3, moving +): ends at the next centreline, y = 4
    fut = prediction.predict_agents(np.array([[0.0, 0.3]]), np.array([[20.0, 2.0]]), lanes, times)
    assert fut[0, -1, 1] == pytest.approx(4.0)
    # towards the road edge, with no lane beyond: keeps its lateral place
    fut = prediction.predict_agents(np.array([[0.0, 4.5]]), np.array([[20.0, 2.0]]), lanes, times)
    assert fut[0, :, 1] == pytest.approx(np.full(6, 4.5))
    # lane keeping with a small sideways drift: constant velocity, as measured
    fut = prediction.predict_agents(np.array([[0.0, 0.0]]), np.array([[20.0, 0.1]]), lanes, times)
    assert fut[0, -1] == pytest.approx([60.0, 0.3])
    # no lanes: plain constant velocity
    fut = prediction.predict_agents(np.array([[0.0, 0.0]]), np.array([[20.0, -3.0]]), [], times)
    assert fut[0, -1] == pytest.approx([60.0, -9.0])


def test_an_agent_at_a_junction_keeps_the_lane_it_drives_along():
    # a road along +x and a lane crossing it at x = 20 along -y (a roundabout's entry, say);
    # a car at 15 m/s along +x right where the two meet is nearer the crossing lane's centreline
    road = np.stack([np.linspace(-50.0, 100.0, 30), np.zeros(30)], -1)
    crossing = np.stack([np.full(20, 20.0), np.linspace(40.0, -40.0, 20)], -1)
    fut = prediction.predict_agents(np.array([[20.0, 1.0]]), np.array([[15.0, 0.0]]), [road, crossing], T)
    assert fut[0, -1] == pytest.approx([20.0 + 15.0 * 3.0, 1.0])  # on along the road, not standing
    # one on the crossing lane, driving along it, is predicted along it
    fut = prediction.predict_agents(np.array([[20.5, 5.0]]), np.array([[0.0, -10.0]]), [road, crossing], T)
    assert fut[0, -1] == pytest.approx([20.5, -25.0])
    # a car standing there has no direction: its nearest lane (the crossing one)
    at = np.array([[20.0, 1.0]])
    still = prediction._own_lanes(at, geo.project_to_polylines_with_tangent(at, [road, crossing])[2],
                         np.zeros((1, 2)), [road, crossing])
    assert still.tolist() == [1]
    # the crossing lane's straight extension past its end does not count as the lane: a car 10 m
    # past the end of a short crossing lane, on it extended, belongs to the road beside it
    stub = np.stack([np.full(5, 40.0), np.linspace(20.0, 10.0, 5)], -1)  # ends at y = 10
    fut = prediction.predict_agents(np.array([[40.0, 0.5]]), np.array([[0.0, 0.0]]), [road, stub], T)
    at = np.array([[40.0, 0.5]])
    owners = prediction._own_lanes(at, geo.project_to_polylines_with_tangent(at, [road, stub])[2], np.zeros((1, 2)),
                          [road, stub])
    assert owners.tolist() == [0] and fut[0, -1] == pytest.approx([40.0, 0.5])


def test_context_from_a_scene_predicts_agents_in_the_ego_frame_with_lanes():
    # ego heading 0.3 rad on a road that runs the same way; a car one lane to the ego's left
    # (+90° side) cuts in at 4 m/s sideways: predicted to stop on the ego's lane centre
    h = 0.3
    c, s_ = np.cos(h), np.sin(h)

    def world(x, y):  # ego-frame point -> world (ego at (100, 50))
        return 100.0 + c * x - s_ * y, 50.0 + s_ * x + c * y

    lanes = [LaneGeometry.from_points(id=f"a>b#{i}", points=[world(-50.0, y), world(200.0, y)], width_m=4.0,
                          speed_limit_mps=30.0) for i, y in enumerate((4.0, 0.0, -4.0))]
    ax, ay = world(20.0, 3.0)
    vx, vy = 20.0 * c - (-4.0) * s_, 20.0 * s_ + (-4.0) * c  # (20, -4) in the ego frame
    agent = AgentState(id=1, x_m=ax, y_m=ay, heading_rad=h - 0.2, speed_mps=float(np.hypot(vx, vy)),
                       vx_mps=vx, vy_mps=vy)
    scene = SceneState(
        scenario="highway-v0", seed=1, episode_id="test", step=10, sim_time_s=1.0, dt_s=0.1,
        ego=EgoState(x_m=100.0, y_m=50.0, heading_rad=h, speed_mps=20.0, accel_mps2=0.0, yaw_rate_radps=0.0),
        agents=[agent], lanes=lanes, ego_lane=1, target_x_m=world(300.0, 0.0)[0],
        target_y_m=world(300.0, 0.0)[1], speed_min_mps=20.0, speed_max_mps=30.0, lane_index=1, lane_count=3)
    ctx = context.ScoringContext.from_scene(scene)
    np.testing.assert_allclose(ctx.agents_future[0, 0], [30.0, 1.0], atol=1e-9)  # 0.5 s: 2 m sideways
    np.testing.assert_allclose(ctx.agents_future[0, -1], [80.0, 0.0], atol=1e-9)  # on the ego lane
    assert ctx.agents_heading[0] == pytest.approx(-0.2)


def _swinging_car_scene(speed_mps: float, yaw_rate_radps: float) -> SceneState:
    """Ego at 14 m/s in lane 0 (y = 0); 40 m ahead in lane 1 (y = 4) a car at y = 3.4 turned 0.3 rad
    towards the ego lane, moving at ``speed_mps`` along its heading (negative: rolling back), its
    heading turning at ``yaw_rate_radps``."""
    car = agent(1, 40.0, 3.4, speed_mps, heading_rad=-0.3, yaw_rate_radps=yaw_rate_radps)
    return SceneState(
        scenario="highway-v0", seed=1, episode_id="test", step=10, sim_time_s=1.0, dt_s=0.1,
        ego=EgoState(x_m=0.0, y_m=0.0, heading_rad=0.0, speed_mps=14.0), agents=[car],
        lanes=straight_lanes(2, x0_m=-50.0), ego_lane=0, target_x_m=300.0, target_y_m=0.0,
        speed_min_mps=20.0, speed_max_mps=30.0, lane_index=0, lane_count=2)


def test_a_car_rolling_back_that_turns_is_predicted_turning_in_place():
    # a car rolling back at 1 m/s that swings towards the ego lane at 0.3 rad/s: its box turns
    # (by at most TURN_MAX_RAD) where it stands sideways, and the ego's plan at its speed meets
    # it within 3 s; held at its heading, it stays out of the ego lane
    keep = straight(14.0)[None]
    ctx = context.ScoringContext.from_scene(_swinging_car_scene(-1.0, -0.3))
    np.testing.assert_allclose(ctx.agents_headings()[0], -0.3 + np.maximum(-0.3 * T, -context.TURN_MAX_RAD))
    np.testing.assert_allclose(ctx.agents_future[0, :, 1], 3.4)  # no sideways drift
    assert collision.collision_check(keep, ctx).c_coll[0] == 1.0
    held = context.ScoringContext.from_scene(_swinging_car_scene(-1.0, 0.0))
    np.testing.assert_allclose(held.agents_headings()[0], -0.3)
    assert collision.collision_check(keep, held).c_coll[0] == 0.0
    # a car going forwards keeps its heading, whatever its yaw rate (a lane changer straightens up)
    for speed in (2.0, 10.0):
        forwards = context.ScoringContext.from_scene(_swinging_car_scene(speed, -0.3))
        np.testing.assert_allclose(forwards.agents_headings()[0], -0.3)
        assert not forwards.agents_yaw_rate.any()


def test_colliding_candidate_never_beats_collision_free_one():
    ctx = road_ctx(agents=[(40.0, 0.0, 0.0)], target=(90.0, 0.0))
    fast = straight(30.0)  # reaches the target exactly but hits the stopped car
    crawl = straight(2.0, accel=-0.5)  # far from the target, collision-free
    res = scorer.score(np.stack([fast, crawl]), ctx)
    assert res.costs["c_coll"].tolist() == [1.0, 0.0]
    assert res.selected == 1


def test_all_colliding_prefers_latest_contact():
    ctx = road_ctx(agents=[(12.0, 0.0, 0.0)], lanes=(0.0,))
    early = straight(20.0)  # contact at 0.5 s
    brake = straight(4.0, accel=-1.0)  # contact later
    res = scorer.score(np.stack([early, brake]), ctx)
    assert (res.costs["c_coll"] == 1).all()
    assert res.first_contact_s[1] > res.first_contact_s[0]
    assert res.selected == 1


def test_total_is_weighted_sum_and_breakdown_is_per_candidate():
    ctx = road_ctx()
    pts = np.stack([straight(25.0), straight(20.0, accel=1.0), straight(25.0, y=0.0)])
    res = scorer.score(pts, ctx, style="aggressive")
    manual = sum(BASE_WEIGHTS[scorer.WEIGHT_OF[k]] * v for k, v in res.costs.items())
    np.testing.assert_allclose(res.total, manual)
    assert set(res.costs) == set(scorer.COST_NAMES)
    assert all(v.shape == (3,) for v in res.costs.values())
    doubled = dict(BASE_WEIGHTS, w_dis=BASE_WEIGHTS["w_dis"] * 2)
    res2 = scorer.score(pts, ctx, doubled, style="aggressive")
    np.testing.assert_allclose(res2.total - res.total, BASE_WEIGHTS["w_dis"] * res.costs["c_dis"])


def test_waypoint_spacing_is_half_a_second():
    # the same geometry read at 0.1 s spacing would be 25x the acceleration
    y = 0.5 * 1.0 * T**2
    pts = np.stack([20 * T, y], -1)[None]
    assert scorer.c_lat(pts, road_ctx().reference, dt_s=0.1)[0] == pytest.approx(
        25 * scorer.c_lat(pts, road_ctx().reference)[0]
    )
    assert context.DT_S == 0.5


def test_bad_candidate_shape_is_rejected():
    with pytest.raises(ValueError, match="shape"):
        scorer.score(np.zeros((6, 2)), road_ctx())


def test_opening_gap_tier_follows_a_faster_car_closely_instead_of_braking_hard():
    # highway-env's spawn: a car 15 m ahead (centre to centre) at 20 m/s, the ego at 14 m/s; holding
    # 14 m/s keeps 5+ m bumper to bumper but not the full 2 m + 1 s·v margin
    hold, brake = straight(14.0), straight(14.0, accel=-7.0)
    pts = np.stack([hold, brake])
    ctx = road_ctx(agents=[(15.0, 0.0, 20.0)], ego_speed=14.0)
    assert collision.collision_check(hold[None], ctx).c_coll[0] == 1.0  # the full margin is violated
    result = scorer.score(pts, ctx, fallback_count=1)
    assert result.selected == 0 and result.margin_tier == 1
    # a car as fast as the ego, or slower, keeps the full margin: the fallback brakes
    for vx in (14.0, 10.0):
        result = scorer.score(pts, road_ctx(agents=[(15.0, 0.0, vx)], ego_speed=14.0), fallback_count=1)
        assert result.selected == 1 and result.margin_tier == 0
    # bare contact with the faster car is still a collision at every tier
    into = straight(25.0)
    result = scorer.score(np.stack([into, brake]), road_ctx(agents=[(8.0, 0.0, 20.0)], ego_speed=14.0), fallback_count=1)
    assert result.selected == 1


def test_a_free_own_candidate_needs_no_narrower_margin():
    ctx = road_ctx(agents=[(80.0, 0.0, 20.0)], ego_speed=14.0)
    result = scorer.score(np.stack([straight(14.0), straight(14.0, accel=-7.0)]), ctx, fallback_count=1)
    assert result.selected == 0 and result.margin_tier == 0


def test_an_escape_keeps_no_time_gap_to_the_lane_it_leaves_but_the_full_margin_elsewhere():
    # a car 12 m ahead in the ego lane at 14 m/s, the ego at 16 m/s behind a pile-up further on:
    # the lane change at +4 m breaks the full margin (2 m + 1 s x v) towards that car only
    ahead = [(12.0, 0.0, 14.0), (50.0, 0.0, 0.0)]
    ctx = road_ctx(agents=ahead, ego_speed=16.0)
    ease = straight(16.0, accel=-4.0)
    right = lane_change(16.0, 4.0)
    full = collision.collision_check(right[None], ctx)
    assert full.c_coll[0] == 1.0 and not full.contact.any()
    result = scorer.score(np.stack([ease, right]), ctx, escape_count=1)
    assert result.costs["c_coll"][1] == 0.0 and result.selected == 1
    # the same car in the lane the escape goes to keeps the full margin: not free
    ctx = road_ctx(agents=[(12.0, 4.0, 14.0), (50.0, 0.0, 0.0)], ego_speed=16.0)
    assert scorer.score(np.stack([ease, right]), ctx, escape_count=1).costs["c_coll"][1] == 1.0
    # towards the lane it leaves the 2 m gap stands: a car 6 m ahead (1 m bumper to bumper) blocks it
    ctx = road_ctx(agents=[(6.0, 0.0, 16.0), (50.0, 0.0, 0.0)], ego_speed=16.0)
    assert scorer.score(np.stack([ease, right]), ctx, escape_count=1).costs["c_coll"][1] == 1.0
    # an own candidate keeps the full margin towards the same car
    assert scorer.score(np.stack([right, ease]), road_ctx(agents=ahead, ego_speed=16.0)).costs["c_coll"][0] == 1.0


def test_a_car_rolling_back_is_predicted_moving_backwards_at_most_rollback_max():
    lanes = straight_lanes(1)
    ego = EgoState(x_m=0.0, y_m=0.0, heading_rad=0.0, speed_mps=3.0)
    back, bounce = agent(1, 20.0, speed_mps=-1.0), agent(2, 60.0, speed_mps=-10.0)  # velocity (speed, 0)
    ctx = context.ScoringContext.from_scene(make_scene(ego=ego, agents=[back, agent(3, 40.0, speed_mps=5.0), bounce],
                                                 lanes=lanes))
    np.testing.assert_allclose(ctx.agents_future[:, -1, 0], [20.0 - 3.0, 40.0 + 15.0, 60.0 - context.ROLLBACK_MAX_MPS * 3.0])
    np.testing.assert_allclose(ctx.agents_vel[:, 0], [-1.0, 5.0, -context.ROLLBACK_MAX_MPS])
    # a plan that stops short of where the rolling car is now breaks the margin of where it will be
    stop = straight(3.0, accel=-1.0)  # 4.5 m on, at rest after 3 s
    assert scorer.score(stop[None], ctx).costs["c_coll"][0] == 0.0
    ctx_near = context.ScoringContext.from_scene(make_scene(ego=ego, agents=[agent(1, 13.0, speed_mps=-1.0)], lanes=lanes))
    ctx_still = context.ScoringContext.from_scene(make_scene(ego=ego, agents=[agent(1, 13.0, speed_mps=0.0)], lanes=lanes))
    assert scorer.score(stop[None], ctx_still).costs["c_coll"][0] == 0.0
    assert scorer.score(stop[None], ctx_near).costs["c_coll"][0] == 1.0
