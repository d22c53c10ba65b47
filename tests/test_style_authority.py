"""Style authority: every weight is a lever with a documented direction, the hard rule moves for no
weight, the candidate set spans paces, and the mock / oracle judge from the scene facts."""

from __future__ import annotations

import itertools
import json
from typing import Any

import numpy as np
import pytest

from services.common import weights as W
from services.common.contract.scene import AgentState, EgoState, LaneGeometry, SceneState
from services.eval.closed_loop import EpisodeRecord, driving_style_figures, time_headway_s
from services.eval.style_authority import FORCED, ForcedStyle, format_table, hook_factory, ratios
from services.planner import context
from services.planner import collision
from services.planner import fts
from services.planner import scorer
from services.planner import style_costs as sc
from services.planner.core import FixedTrajectorySet, PlanningCycle, proposed_index, with_pace_variants
from services.style import judges
from services.style.answer import Decision, answer_schema, parse_answer
from services.style.backends import BackendError, make_backend
from services.style.facts import SceneFacts
from services.style.labelling import label
from tests.conftest import road_ctx

# ----------------------------------------------------------------------------- scenes
#: Scenes where the levers are measured: a free road, a slower leader 35 m ahead with a free lane
#: beside, a slower leader 30 m ahead (1.25 s), a navigation target in the next lane behind a
#: leader 45 m ahead (and behind a slower one, 16 m/s, 40 m ahead).
SCENES = {
    "free": dict(agents=[], ego_speed=20.0),
    "leader": dict(agents=[(35.0, 0.0, 17.0)], ego_speed=20.0),
    "close": dict(agents=[(30.0, 0.0, 15.0)], target=(60.0, 0.0), ego_speed=20.0),
    "target_left": dict(agents=[(45.0, 0.0, 18.0)], target=(60.0, -4.0), ego_speed=20.0),
    "slow_target_left": dict(agents=[(40.0, 0.0, 16.0)], target=(60.0, -4.0), ego_speed=20.0),
}


def spread(ctx: context.ScoringContext) -> np.ndarray:
    """FTS's eight members at 20 m/s and their pace variants."""
    own = fts.propose(ctx, ctx.ego_speed_mps, lane_width_m=4.0)
    return np.concatenate([own, sc.pace_variants(own, 30.0)])


def select(scene: str, style: str, adjustment: W.Adjustment | None) -> tuple[int, scorer.ScoreResult, np.ndarray]:
    ctx = road_ctx(**SCENES[scene])
    pts = spread(ctx)
    w = W.apply(W.BASE_WEIGHTS, [adjustment] if adjustment else [])
    result = scorer.score(pts, ctx, w, style)
    return result.selected, result, pts


def lever(weight: str, scene: str, style: str) -> tuple[dict, dict]:
    """(raised, cut): the selected candidate's costs and plan with ``weight`` at the top of level I
    and at the bottom of level III (w_coll, never lowered: at base)."""
    out = []
    for adj in (W.Adjustment(weight, "I", 3.0),
                None if weight in W.NEVER_LOWERED else W.Adjustment(weight, "III", 0.1)):
        i, result, pts = select(scene, style, adj)
        out.append({"index": i, "costs": {k: float(v[i]) for k, v in result.costs.items()}, "plan": pts[i]})
    return out[0], out[1]


def end_speed(plan: np.ndarray) -> float:
    return float(np.linalg.norm(plan[-1] - plan[-2]) / context.DT_S)


# ----------------------------------------------------------------------------- one lever per weight
def test_w_speed_aggressive_raised_drives_faster_cut_holds_speed():
    raised, cut = lever("w_speed", "free", "aggressive")
    assert raised["index"] != cut["index"]
    assert end_speed(raised["plan"]) > end_speed(cut["plan"]) + 1.0
    assert raised["costs"]["c_speed"] < cut["costs"]["c_speed"]


def test_w_speed_conservative_raised_slows_towards_the_conservative_target():
    raised, cut = lever("w_speed", "free", "conservative")
    assert raised["index"] != cut["index"]
    assert end_speed(raised["plan"]) < end_speed(cut["plan"]) - 1.0


def test_w_dis_raised_makes_the_progress_the_style_asks_for():
    raised, cut = lever("w_dis", "free", "aggressive")  # aggressive: further
    assert raised["index"] != cut["index"] and raised["plan"][-1, 0] > cut["plan"][-1, 0] + 1.0
    raised, cut = lever("w_dis", "free", "conservative")  # conservative: no further than its pace
    assert raised["index"] != cut["index"] and raised["plan"][-1, 0] < cut["plan"][-1, 0] - 1.0


def test_w_coll_raised_buys_headway():
    raised, base = lever("w_coll", "close", "conservative")
    assert raised["index"] != base["index"]
    assert raised["costs"]["c_coll"] < base["costs"]["c_coll"]  # less graded risk ...
    assert raised["plan"][-1, 0] < base["plan"][-1, 0] - 1.0  # ... by staying further back
    assert raised["costs"]["c_coll"] < 1.0 and base["costs"]["c_coll"] < 1.0  # both collision-free


def test_w_lon_raised_accelerates_less():
    raised, cut = lever("w_lon", "free", "aggressive")
    assert raised["index"] != cut["index"]
    assert raised["costs"]["c_lon"] < cut["costs"]["c_lon"]
    assert abs(end_speed(raised["plan"]) - 20.0) < abs(end_speed(cut["plan"]) - 20.0)


def test_w_lat_raised_stays_in_lane():
    raised, cut = lever("w_lat", "target_left", "conservative")
    assert raised["index"] != cut["index"]
    assert abs(raised["plan"][-1, 1]) < 1.0 < abs(cut["plan"][-1, 1])  # cut: changes lanes


def test_w_cent_raised_stays_in_lane():
    raised, cut = lever("w_cent", "leader", "aggressive")
    assert raised["index"] != cut["index"]
    assert raised["costs"]["c_cent"] < cut["costs"]["c_cent"]
    assert abs(raised["plan"][-1, 1]) < 1.0 < abs(cut["plan"][-1, 1])


def test_w_dev_raised_heads_for_the_target():
    raised, cut = lever("w_dev", "slow_target_left", "aggressive")  # the target lies in the next lane
    assert raised["index"] != cut["index"]
    assert raised["costs"]["c_dev"] < cut["costs"]["c_dev"]
    assert raised["plan"][-1, 1] < -2.0 < cut["plan"][-1, 1]  # raised: into the target's lane


# ----------------------------------------------------------------------------- the hard rule
def test_no_weight_in_the_levels_makes_a_colliding_candidate_win():
    """Every level extreme of every weight, under both styles: where a collision-free candidate
    exists the choice is collision-free, and the collision margin itself is the same."""
    ctx = road_ctx(agents=[(40.0, 0.0, 15.0), (5.0, -4.0, 20.0)], ego_speed=20.0)
    pts = spread(ctx)
    hard = collision.collision_check(pts, ctx).c_coll
    assert hard.min() == 0.0 and hard.max() == 1.0  # the scene has both kinds
    extremes = [[W.Adjustment(name, level, factor)] for name in W.WEIGHT_NAMES
                for level, factor in (("I", 3.0), ("III", 0.1)) if not (name in W.NEVER_LOWERED and level == "III")]
    extremes += [list(adj) for adj, _ in FORCED.values()]
    for adjustments, style in itertools.product(extremes, ("aggressive", "conservative", None)):
        result = scorer.score(pts, ctx, W.apply(W.BASE_WEIGHTS, adjustments), style)
        assert hard[result.selected] == 0.0, (adjustments, style)
        assert np.array_equal(result.costs["c_coll"] >= 1.0, hard == 1.0)  # graded risk stays below 1


def test_without_a_style_the_scorer_is_the_base_dats():
    ctx = road_ctx(agents=[(35.0, 0.0, 17.0)], ego_speed=20.0)
    pts = fts.propose(ctx, 20.0, lane_width_m=4.0)
    result = scorer.score(pts, ctx, None, None)
    assert np.array_equal(result.costs["c_lon"], scorer.c_lon(pts))
    assert np.array_equal(result.costs["c_dis"], scorer.c_dis(pts, ctx.target, ctx.speed_max_mps))
    assert set(np.unique(result.costs["c_coll"])) <= {0.0, 1.0}


# ----------------------------------------------------------------------------- cost terms
def test_graded_risk_falls_with_the_gap_and_the_closing_speed():
    ctx = road_ctx(agents=[(30.0, 0.0, 20.0)], ego_speed=20.0)
    t = context.DT_S * np.arange(1, 7)
    plans = np.stack([np.stack([v * t, np.zeros(6)], -1) for v in (22.0, 20.0, 18.0, 15.0)])
    _, unit, speed = collision._ego_poses(*collision._segments(plans), context.DT_S)
    risk = sc.c_risk(plans, unit, speed, ctx.agents_future, ctx.agents_length, ctx.ego_length_m, 3.0)
    assert np.all(np.diff(risk) < 0) and risk[0] > 0.1
    far = road_ctx(agents=[(150.0, 0.0, 20.0)], ego_speed=20.0)
    assert np.all(sc.c_risk(plans, unit, speed, far.agents_future, far.agents_length, far.ego_length_m, 3.0) == 0.0)
    shorter = sc.c_risk(plans, unit, speed, ctx.agents_future, ctx.agents_length, ctx.ego_length_m, 1.5)
    assert np.all(shorter <= risk) and shorter[-1] < risk[-1]  # a shorter wanted gap: less risk


def test_c_lon_counts_the_step_from_the_measured_acceleration():
    t = context.DT_S * np.arange(1, 7)
    braking = np.stack([20.0 * t - 0.5 * 2.0 * t**2, np.zeros(6)], -1)[None]
    steady = sc.c_lon_style(braking, 20.0, -2.0)  # already braking at 2 m/s²: no step
    sudden = sc.c_lon_style(braking, 20.0, 0.0)  # from cruising: a step of 2 m/s²
    assert sudden[0] > steady[0] > 0.0


def test_target_speeds_by_style():
    assert sc.target_speed("aggressive", 20.0, 30.0, 17.0) == 30.0
    assert sc.target_speed("conservative", 20.0, 30.0, None) == pytest.approx(16.0)
    assert sc.target_speed("conservative", 20.0, 30.0, 12.0) == 12.0  # at most the leader's speed
    assert sc.target_speed("conservative", 20.0, 30.0, 0.0) == sc.MIN_TARGET_SPEED_MPS
    with pytest.raises(ValueError, match="unknown style"):
        sc.target_speed("sporty", 20.0, 30.0, None)


def test_the_aggressive_target_eases_off_towards_a_slow_leader_in_the_path():
    t = context.DT_S * np.arange(1, 7)
    plans = np.stack([np.stack([25.0 * t, np.zeros(6)], -1), np.stack([25.0 * t, np.full(6, 4.0)], -1)])
    _, unit, _ = collision._ego_poses(*collision._segments(plans), context.DT_S)
    queue = road_ctx(agents=[(80.0, 0.0, 8.0)], ego_speed=25.0)  # a car crawling 80 m ahead in the lane
    leader = sc.path_leader(plans, unit, queue.agents_future, queue.agents_length, queue.ego_length_m)
    v = sc.approach_speed(leader, 1.5)
    # v_lead + √(2·b·(gap − τ·v_lead)) at the plan's end: the first plan must slow, the second, in the
    # lane beside, has nobody in its path
    gap = 80.0 + 8.0 * 3.0 - 75.0 - queue.ego_length_m
    assert v[0] == pytest.approx(8.0 + np.sqrt(2.0 * sc.APPROACH_DECEL_MPS2 * (gap - 1.5 * 8.0)), abs=0.3)
    assert v[0] < 25.0 and np.isinf(v[1])
    assert np.all(sc.approach_speed(leader, 1.5, 4.0) > v[0])  # braking harder allows more speed
    stopped = road_ctx(agents=[(80.0, 0.0, 0.0)], ego_speed=25.0)  # the plan ends at its bumper: stand
    near = sc.path_leader(plans, unit, stopped.agents_future, stopped.agents_length, stopped.ego_length_m)
    assert sc.approach_speed(near, 1.5)[0] == pytest.approx(0.0)


def test_the_aggressive_choice_slows_for_a_queue_ahead_and_keeps_the_top_speed_where_it_is_free():
    queue = road_ctx(agents=[(70.0, y, 8.0) for y in (-4.0, 0.0, 4.0)], ego_speed=25.0)  # every lane
    free = road_ctx(agents=[], ego_speed=25.0)
    aggressive = W.apply(W.BASE_WEIGHTS, list(FORCED["aggressive"][0]))
    for ctx, slower in ((queue, True), (free, False)):
        pts = spread(ctx)
        result = scorer.score(pts, ctx, aggressive, "aggressive")
        assert (result.target_speed_mps < 25.0) == slower
        assert (end_speed(pts[result.selected]) < 25.0) == slower
    assert scorer.score(spread(free), free, aggressive, "aggressive").target_speed_mps == free.speed_max_mps


def test_pace_variants_keep_the_path_and_move_the_timing():
    t = context.DT_S * np.arange(1, 7)
    curve = np.stack([20.0 * t, 0.02 * (20.0 * t) ** 2 / 20.0], -1)[None]  # a gentle bend
    slow, fast = sc.pace_variants(curve, 30.0, (-1.0, 1.0))
    arc = lambda p: np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(np.vstack([[0, 0], p]), axis=0), axis=1))])
    assert arc(fast)[-1] > arc(curve[0])[-1] + 3.0 > arc(slow)[-1] + 6.0
    for p in slow:  # the slow variant lies on the original path (within the polyline's chord error)
        assert abs(p[1] - 0.02 * p[0] ** 2 / 20.0) < 0.1
    standing = np.zeros((1, 6, 2))
    slower = sc.pace_variants(standing, 30.0, (-1.0,))
    assert np.all(slower == 0.0)  # never backwards
    capped = sc.pace_variants(np.stack([29.0 * t, np.zeros(6)], -1)[None], 30.0, (3.0,))
    assert np.all(np.diff(np.vstack([[0, 0], capped[0]])[:, 0]) <= 30.0 * context.DT_S + 1e-9)


def _escape_taken(agents, style) -> bool:
    ctx = road_ctx(agents=agents, ego_speed=20.0)
    own = fts.propose(ctx, 20.0, lane_width_m=4.0, profiles=tuple(p for p in fts.PROFILES if p[1] == 0))
    if style is not None:
        own = np.concatenate([own, sc.pace_variants(own, 30.0)])
    esc = fts.propose_escapes(ctx, 20.0, lane_width_m=4.0)
    fb = fts.propose(ctx, 20.0, lane_width_m=4.0, profiles=fts.SAFETY_PROFILES)
    r = scorer.score(np.concatenate([own, esc, fb]), ctx, None, style, fallback_count=len(fb), escape_count=len(esc))
    return len(own) <= r.selected < len(own) + len(esc)


def test_styles_change_how_eager_the_escapes_are():
    far_leader = [(80.0, 0.0, 18.0)]  # MOBIL's gain is small: only the aggressive driver passes
    assert [_escape_taken(far_leader, s) for s in (None, "aggressive", "conservative")] == [False, True, False]
    nearer = [(50.0, 0.0, 20.0), (100.0, -4.0, 20.0), (100.0, 4.0, 20.0)]  # the conservative one stays
    assert [_escape_taken(nearer, s) for s in (None, "aggressive", "conservative")] == [True, True, False]
    agg, base, con = (sc.MOBIL_BY_STYLE[k] for k in ("aggressive", None, "conservative"))
    assert agg.min_gain_mps2 < base.min_gain_mps2 < con.min_gain_mps2
    assert agg.max_braking_imposed_mps2 == base.max_braking_imposed_mps2 > con.max_braking_imposed_mps2
    assert agg.by_cost and not base.by_cost and not con.by_cost


# ----------------------------------------------------------------------------- the planning cycle
def _scene(step: int = 0) -> SceneState:
    xs = np.linspace(-50.0, 250.0, 31)
    lanes = [LaneGeometry.from_points(id=f"l{i}", points=np.stack([xs, np.full_like(xs, 4.0 * i)], -1).tolist(),
                          width_m=4.0, speed_limit_mps=30.0) for i in range(3)]
    return SceneState(
        step=step, sim_time_s=0.1 * step, dt_s=0.1, seed=1, episode_id="test", scenario="highway-4-2.0",
        ego=EgoState(x_m=0.0, y_m=4.0, heading_rad=0.0, speed_mps=20.0, length_m=5.0, width_m=2.0),
        agents=[AgentState(id=1, x_m=40.0, y_m=4.0, heading_rad=0.0, speed_mps=17.0, vx_mps=17.0, vy_mps=0.0,
                           length_m=5.0, width_m=2.0)],
        lanes=lanes, ego_lane=1, lane_index=1, lane_count=3, target_x_m=90.0, target_y_m=4.0,
        speed_min_mps=20.0, speed_max_mps=30.0)


def test_a_style_in_force_adds_pace_variants_and_none_leaves_the_set_alone():
    cycle = PlanningCycle(FixedTrajectorySet())
    base = cycle.run(_scene())
    assert len(base.candidates) == len(fts.PROFILES)
    styled = cycle.run(_scene(), W.apply(W.BASE_WEIGHTS, list(FORCED["conservative"][0])), "conservative")
    assert len(styled.candidates) == len(fts.PROFILES) * (1 + len(sc.PACE_OFFSETS_MPS2))
    assert styled.pace_variant == (styled.result.selected >= len(fts.PROFILES))


def test_with_pace_variants_keeps_escapes_and_fallbacks_last():
    ctx = road_ctx(ego_speed=20.0)
    proposed = np.arange(7 * 6 * 2, dtype=float).reshape(7, 6, 2)  # 4 own, 1 escape, 2 fallbacks
    out, n = with_pace_variants(proposed, ctx, "aggressive", escape_count=1, fallback_count=2)
    assert n == 4 * len(sc.PACE_OFFSETS_MPS2)
    assert np.array_equal(out[:4], proposed[:4]) and np.array_equal(out[-3:], proposed[-3:])
    assert proposed_index(2, 7, n, 1, 2) == 2
    assert proposed_index(4, 7, n, 1, 2) is None  # a variant
    assert proposed_index(4 + n, 7, n, 1, 2) == 4  # the escape
    assert proposed_index(len(out) - 1, 7, n, 1, 2) == 6
    same, zero = with_pace_variants(proposed, ctx, None, 1, 2)
    assert same is proposed and zero == 0


# ----------------------------------------------------------------------------- forced regimes
def test_forced_regimes_are_the_level_extremes_through_the_gate():
    agg, con = ForcedStyle("aggressive"), ForcedStyle("conservative")
    assert agg.style == "aggressive" and agg.weights["w_speed"] == 3.0 * W.BASE_WEIGHTS["w_speed"]
    assert con.weights["w_coll"] == 3.0 * W.BASE_WEIGHTS["w_coll"] and con.weights["w_dis"] == pytest.approx(0.15)
    for style in ("aggressive", "conservative"):  # the same updates the fixed mock answers with
        decision = parse_answer(json.dumps(judges.extreme_answer(style)))
        assert isinstance(decision, Decision)
        assert decision.resolved_weights() == pytest.approx(ForcedStyle(style).weights)
    assert hook_factory("base") is None
    with pytest.raises(ValueError, match="unknown regime"):
        hook_factory("sporty")


def test_the_authority_table_and_ratios():
    def rep(speed, thw, comfort):
        return {"planner": "fts", "scenario": "s", "episodes": 2, "collisions": 0, "success_rate": 1.0,
                "mean_speed_mps": speed, "time_headway_s_mean": thw, "time_headway_s_p10": thw,
                "headway_under_1s_share": 0.0, "lane_changes_per_km": 1.0, "rms_accel_mps2": 0.5,
                "rms_jerk_mps3": 1.0, "comfort_rate_executed": comfort}
    rows = [{**rep(18.0, 1.8, 0.95), "regime": "base"}, {**rep(20.0, 1.4, 0.9), "regime": "aggressive"},
            {**rep(16.0, 2.6, 0.99), "regime": "conservative"}]
    (r,) = ratios(rows)
    assert r["speed_ratio_aggressive_over_conservative"] == pytest.approx(1.25)
    assert r["headway_gain_conservative_s"] == pytest.approx(1.2)
    assert r["comfort_conservative_minus_base"] == pytest.approx(0.04)
    assert "| fts | s | conservative | 1.00 | 0/2 | 16.00 | 2.60 |" in format_table(rows)


# ----------------------------------------------------------------------------- driving figures
def test_time_headway_and_lane_changes_from_the_scenes():
    scene = _scene()
    assert time_headway_s(scene) == pytest.approx((40.0 - 5.0) / 20.0)
    record = EpisodeRecord(scenario="s", seed=1, planner="fts", dt_s=0.1)
    for k in range(20):
        s = _scene(k)
        record.add_scene(SceneState(**{**{f: getattr(s, f) for f in s.__struct_fields__},
                                       "ego": EgoState(x_m=2.0 * k, y_m=4.0, heading_rad=0.0, speed_mps=20.0,
                                                       length_m=5.0, width_m=2.0),
                                       "lane_index": 1 if k < 10 else 2}))
    figures = driving_style_figures(record)
    assert figures["lane_changes"] == 1
    assert figures["lane_changes_per_km"] == pytest.approx(1 / 0.038)
    # the gap 40 - x - 5 m at 20 m/s falls under 1 s once x > 15 m: steps 8..19 of 20
    assert figures["headway_under_1s_share"] == pytest.approx(12 / 20)
    assert figures["time_headway_s_mean"] == pytest.approx(np.mean([max(35.0 - 2.0 * k, 0.0) / 20.0 for k in range(20)]))


# ----------------------------------------------------------------------------- mock and oracle
BASE_FACTS: dict[str, Any] = {
    "kind": "highway", "speed_mps": 20.0, "lane_index": 1, "lane_count": 3, "n_vehicles_50m": 4,
    "nearest_ahead_gap_m": None, "nearest_ahead_rel_speed_mps": None, "nearest_behind_gap_m": None,
    "left_lane_free": False, "right_lane_free": False, "speed_min_mps": 20.0, "speed_max_mps": 30.0,
}


def facts(**changes: Any) -> SceneFacts:
    return SceneFacts(**{**BASE_FACTS, **changes})


def test_the_mock_judges_by_the_leader_and_the_way_past_not_by_a_count():
    crowded_but_free = facts(n_vehicles_50m=9, nearest_ahead_gap_m=70.0, nearest_ahead_rel_speed_mps=0.0)
    assert judges.driver_judgement(crowded_but_free)["style"] == "aggressive"
    boxed_close = facts(n_vehicles_50m=2, nearest_ahead_gap_m=18.0, nearest_ahead_rel_speed_mps=-1.0)
    assert judges.driver_judgement(boxed_close)["style"] == "conservative"
    closing_fast = facts(nearest_ahead_gap_m=60.0, nearest_ahead_rel_speed_mps=-12.0)
    assert judges.driver_judgement(closing_fast)["style"] == "conservative"
    way_past = facts(nearest_ahead_gap_m=25.0, nearest_ahead_rel_speed_mps=-2.0, left_lane_free=True)
    assert judges.driver_judgement(way_past)["style"] == "aggressive"
    assert judges.driver_judgement(facts(kind="roundabout"))["style"] == "conservative"
    # a queue crawling at 8 m/s on a 20-30 m/s road, 18 m ahead at the same speed: a jam, not a gap
    jam = facts(speed_mps=8.0, nearest_ahead_gap_m=18.0, nearest_ahead_rel_speed_mps=0.0)
    assert judges.driver_judgement(jam)["style"] == "conservative"
    assert judges.driver_risk(jam)[0] == pytest.approx(1.0)
    flowing = facts(speed_mps=18.0, nearest_ahead_gap_m=40.0, nearest_ahead_rel_speed_mps=0.0)  # 2.2 s
    assert judges.driver_judgement(flowing)["style"] == "aggressive"
    for f in (crowded_but_free, boxed_close, closing_fast, way_past, jam):
        assert isinstance(parse_answer(json.dumps(judges.driver_judgement(f))), Decision)


def _ego_frame() -> bytes:
    import cv2

    img = np.full((200, 200, 3), 100, np.uint8)
    cv2.rectangle(img, (90, 95), (117, 105), (0, 200, 50), -1)  # the ego, BGR of RGB(50, 200, 0)
    ok, jpeg = cv2.imencode(".jpg", img)
    assert ok
    return jpeg.tobytes()


MESSAGES = [{"role": "user", "content": "How should the car drive?"}]


def test_mock_answers_from_the_facts_given_and_fixed_styles_answer_the_extremes():
    frame = _ego_frame()
    close = facts(nearest_ahead_gap_m=15.0, nearest_ahead_rel_speed_mps=-3.0)
    answer = parse_answer(make_backend("mock://").ask(frame, MESSAGES, answer_schema(), 1.0, facts=close).text)
    assert isinstance(answer, Decision) and answer.style == "conservative"
    for style in ("aggressive", "conservative"):
        fixed = make_backend(f"mock://?style={style}").ask(frame, MESSAGES, answer_schema(), 1.0, facts=close)
        assert json.loads(fixed.text) == judges.extreme_answer(style)
    with pytest.raises(ValueError, match="style='sporty'"):
        make_backend("mock://?style=sporty")


def test_oracle_answers_with_the_labelling_rule_and_needs_the_facts():
    oracle = make_backend("oracle://")
    frame = _ego_frame()
    for f in (facts(), facts(nearest_ahead_gap_m=15.0, nearest_ahead_rel_speed_mps=-3.0), facts(kind="merge")):
        assert json.loads(oracle.ask(frame, MESSAGES, answer_schema(), 1.0, facts=f).text) == label(f)
    with pytest.raises(BackendError, match="scene facts"):
        oracle.ask(frame, MESSAGES, answer_schema(), 1.0)
    with pytest.raises(ValueError, match="oracle takes no"):
        make_backend("oracle://host:1/x")


def test_style_effect_splits_the_episode_by_the_style_in_force():
    from services.eval.closed_loop import merge_style_effects, style_effect

    record = EpisodeRecord(scenario="s", seed=1, planner="fts", dt_s=0.1)
    record.speeds = [10.0] * 4 + [20.0] * 6
    record.headways_s = [1.0] * 4 + [float("nan")] * 3 + [3.0] * 3
    record.styles = [None] * 4 + ["aggressive"] * 6
    effect = style_effect(record)
    assert effect["base"] == {"share": 0.4, "mean_speed_mps": 10.0, "time_headway_s_mean": 1.0}
    assert effect["aggressive"] == {"share": 0.6, "mean_speed_mps": 20.0, "time_headway_s_mean": 3.0}
    merged = merge_style_effects([{"steps": 10, "style_effect": effect},
                                  {"steps": 30, "style_effect": {"aggressive": {"share": 1.0, "mean_speed_mps": 24.0,
                                                                               "time_headway_s_mean": 2.0}}}])
    assert merged["base"]["share"] == pytest.approx(4 / 40)
    assert merged["aggressive"]["mean_speed_mps"] == pytest.approx((6 * 20.0 + 30 * 24.0) / 36)


def test_the_plan_message_carries_the_style_target_speed():
    import msgspec

    from services.common.contract.plan import PlanMessage

    cycle = PlanningCycle(FixedTrajectorySet())
    result = cycle.run(_scene(), W.apply(W.BASE_WEIGHTS, list(FORCED["conservative"][0])), "conservative")
    assert result.result.target_speed_mps == pytest.approx(16.0)  # 0.8 × 20 m/s, the leader is faster
    assert cycle.run(_scene()).result.target_speed_mps == 0.0
    msg = PlanMessage(step=0, sim_time_s=0.0, candidates=[[(1.0, 0.0)]], costs={"C_total": [0.0]}, selected=0,
                      weights=dict(W.BASE_WEIGHTS), style="conservative", cycle_latency_ms=1.0, planner="fts",
                      target_speed_mps=16.0)
    assert msgspec.msgpack.decode(msgspec.msgpack.encode(msg), type=PlanMessage).target_speed_mps == 16.0
    with pytest.raises(ValueError, match="target_speed_mps"):
        PlanMessage(**{**{f: getattr(msg, f) for f in msg.__struct_fields__}, "target_speed_mps": -1.0})


@pytest.mark.parametrize("regime", sorted(FORCED))
def test_below_the_full_margin_a_style_has_no_say(regime):
    """2 m behind a slower car at 25 m/s no plan keeps the full margin: the choice among the
    braking plans is the base DATS's, whatever the style's weights and pace variants. Priced with
    the style's terms, a variant braking 0.75 m/s² less than its plan won."""
    from services.planner import scorer
    from services.planner.style_costs import pace_variants
    from tests.conftest import road_ctx, straight

    ctx = road_ctx(agents=[(7.0, 0.0, 22.0)], ego_speed=25.0)
    own = np.stack([straight(25.0, a) for a in (-7.0, -6.0, -5.0, -3.0)])
    variants = pace_variants(own, 30.0)
    candidates = np.concatenate([own, variants])
    adjustments, style = FORCED[regime]
    weights = W.apply(W.BASE_WEIGHTS, adjustments)
    base = scorer.score(own, ctx)
    assert (base.costs["c_coll"] == 1).all()
    assert scorer.score(candidates, ctx, weights, style, variant_count=len(variants)).selected == base.selected
    assert scorer.score(candidates, ctx, weights, style).selected >= len(own)  # were they the style's own
