"""The hard rule under any weights (hypothesis): random scenes and agents × random valid updates
through the weights gate × style × with or without fallbacks and escapes.

Whatever the weights, C_coll marks exactly the candidates the hard check (``collision``) says
collide, and the choice is collision-free wherever a collision-free candidate exists. Two
exceptions are the design's own: with no own candidate free at the full margin, an own candidate
free at a narrower margin tier comes before a braking fallback; and an escape is a way out only
where MOBIL wants its lane change (then it is taken free, or not at all) (docs/design/scorer.md,
"Scale: collision-free first", "Margin tiers", "Escapes"). The own paths driven slower join the
set only where the choice would otherwise be a braking fallback (docs/design/diffusion.md,
"Slower paths").
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from services.common import weights as W
from services.common.contract.scene import AgentState, EgoState
from services.planner import context
from services.planner import collision
from services.planner import fts
from services.planner import scorer
from services.planner.core import choose, needs_slower_paths, with_pace_variants
from services.planner.diffusion_proposer import SLOWER_PACES_MPS2 as DIFFUSION_SLOWER_PACES
from services.planner.style_costs import pace_variants
from tests.conftest import make_scene, straight_lanes

LANE_WIDTH_M = 4.0


@st.composite
def adjustments(draw) -> list[W.Adjustment]:
    """A valid update: some weights, each at a level and a factor inside its range (``w_coll``
    never lowered), extremes included."""
    chosen = draw(st.lists(st.sampled_from(W.WEIGHT_NAMES), unique=True, max_size=len(W.WEIGHT_NAMES)))
    out = []
    for name in chosen:
        levels = ("I", "II") if name in W.NEVER_LOWERED else tuple(W.LEVEL_RANGES)
        level = draw(st.sampled_from(levels))
        low, high = W.LEVEL_RANGES[level]
        out.append(W.Adjustment(name, level, draw(st.one_of(st.sampled_from((low, high)), st.floats(low, high)))))
    return out


@st.composite
def agents(draw, n_lanes: int, ego_lane: int, ego_speed: float, leader: bool | None = None) -> list[AgentState]:
    """Cars anywhere on the road, some rolling back; often (``leader``: always) a leader close ahead
    in the ego's lane, slower (no own candidate may keep the margin) or faster (free only at the
    opening tier)."""
    cars = []
    leader = draw(st.booleans()) if leader is None else leader
    for i in range(draw(st.integers(1 if leader else 0, 6))):
        lane = draw(st.integers(0, n_lanes - 1))
        dx = draw(st.floats(-30.0, 90.0))
        speed = draw(st.one_of(st.floats(0.0, 32.0), st.floats(-3.0, 0.0)))  # some roll back
        if leader and i == 0:
            lane, dx = ego_lane, draw(st.floats(7.0, 30.0))
            speed = max(ego_speed + draw(st.floats(-10.0, 8.0)), 0.0)
        if lane == ego_lane and abs(dx) < 6.0:
            dx = 6.0 if dx >= 0 else -6.0  # not on top of the ego now
        heading = draw(st.floats(-0.15, 0.15))
        y = lane * LANE_WIDTH_M + draw(st.floats(-1.0, 1.0))
        cars.append(AgentState(id=i + 1, x_m=dx, y_m=y, heading_rad=heading, speed_mps=speed,
                               vx_mps=speed * float(np.cos(heading)), vy_mps=speed * float(np.sin(heading)),
                               yaw_rate_radps=draw(st.sampled_from((0.0, 0.3, -0.3)))))
    return cars


@st.composite
def cases(draw, closing: bool = False):
    """A scene, own candidates, an update, a style and the set's layout. ``closing``: a leader
    always, and a learned-like set (no hard braking among the own candidates)."""
    n_lanes = draw(st.integers(1, 4))
    ego_lane = draw(st.integers(0, n_lanes - 1))
    speed = draw(st.floats(0.0, 30.0))
    ego = EgoState(x_m=0.0, y_m=ego_lane * LANE_WIDTH_M + draw(st.floats(-0.8, 0.8)),
                   heading_rad=draw(st.floats(-0.1, 0.1)), speed_mps=speed, accel_mps2=draw(st.floats(-4.0, 2.0)))
    scene = make_scene(ego=ego, agents=draw(agents(n_lanes, ego_lane, speed, leader=True if closing else None)),
                       ego_lane=ego_lane,
                       lanes=straight_lanes(n_lanes, LANE_WIDTH_M, x0_m=-100.0, x1_m=400.0),
                       target_y_m=draw(st.integers(0, n_lanes - 1)) * LANE_WIDTH_M)
    # own candidates: some of the FTS set and a few more of the same kind (lane shift in lanes,
    # acceleration m/s²); half the time like a learned set, which seldom brakes and never hard
    learned = closing or draw(st.booleans())
    pool = [p for p in fts.PROFILES if not learned or p not in fts.SAFETY_PROFILES]
    chosen = draw(st.lists(st.sampled_from(pool), min_size=1, unique=True))
    extra = draw(st.lists(st.tuples(st.integers(-1, 1), st.floats(-1.0 if learned else -8.0, 3.0)), max_size=4))
    profiles = tuple(chosen) + tuple((f"extra{i}", lat, acc) for i, (lat, acc) in enumerate(extra))
    return dict(scene=scene, profiles=profiles, adjustments=draw(adjustments()),
                style=draw(st.sampled_from((None, "aggressive", "conservative"))),
                fallbacks=draw(st.booleans()), escapes=draw(st.booleans()), escape_side=draw(st.sampled_from((-1, 0, 1))))


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cases())
def test_no_valid_weights_make_the_scorer_take_a_colliding_candidate_over_a_free_one(case):
    scene = case["scene"]
    ctx = context.ScoringContext.from_scene(scene)
    speed = scene.ego.speed_mps
    parts = [fts.propose(ctx, speed, LANE_WIDTH_M, profiles=case["profiles"])]
    escape_count = fallback_count = 0
    if case["escapes"]:
        parts.append(fts.propose_escapes(ctx, speed, LANE_WIDTH_M))
        escape_count = len(parts[-1])
    if case["fallbacks"]:
        parts.append(fts.propose(ctx, speed, LANE_WIDTH_M, profiles=fts.SAFETY_PROFILES))
        fallback_count = len(parts[-1])
    style = case["style"]
    points, n_variants = with_pace_variants(np.concatenate(parts), ctx, style, escape_count, fallback_count)
    weights = W.apply(W.BASE_WEIGHTS, case["adjustments"])
    result = scorer.score(points, ctx, weights, style, fallback_count=fallback_count, escape_count=escape_count,
                     escape_side=case["escape_side"] if escape_count else 0, variant_count=n_variants)

    n = len(points)
    index = np.arange(n)
    own = index < n - fallback_count - escape_count
    escape = ~own & (index < n - fallback_count)
    fallback = index >= n - fallback_count
    proposed = own & (index < n - fallback_count - escape_count - n_variants)  # not a pace variant
    check = collision.collision_check(points, ctx)
    hard = check.c_coll == 1.0
    bare = (check.contact | check.offroad | check.edge_hit | check.reverse | check.tight_turn).any(axis=1)
    first = check.first_contact_s()
    marked = result.costs["c_coll"] >= 1.0  # a style's graded risk stays below 1

    # C_coll is the hard check: exactly, for own candidates and fallbacks; an escape is judged at the
    # leaving margin, narrower only towards the cars of the lane it leaves (every bare violation stands)
    assert np.array_equal(marked[~escape], hard[~escape])
    assert not (marked & ~hard).any()
    assert not (escape & ~marked & bare).any()

    selected = result.selected
    free = ~marked
    event("an own candidate free" if (free & own).any() else "only fallbacks (and escapes) free"
          if (free & fallback).any() else "only escapes free" if free.any() else "none free")
    event("an escape taken" if escape[selected] else "a fallback taken" if fallback[selected] else "an own one taken")
    event(f"margin tier {result.margin_tier}")
    if (free & own).any():  # some own candidate keeps the full margin: the choice is free, never a fallback
        assert free[selected] and not fallback[selected] and result.margin_tier == 0
    elif (free & fallback).any():  # only fallbacks (and escapes) are free: a free one, or an own one at a narrower margin
        assert free[selected] or (proposed[selected] and result.margin_tier >= 1)
    if escape[selected]:  # an escape is taken only free (and where MOBIL wants it: else it is no way out)
        assert free[selected]
    if result.margin_tier:  # taken at a narrower margin: own, proposed, and free of any bare violation
        assert proposed[selected] and not bare[selected]
    # whatever else: never a contact sooner than the latest one the rule could have had
    assert first[selected] >= first[proposed | fallback].max()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cases(closing=True))
def test_slower_paths_come_only_before_a_fallback_and_are_taken_only_free(case):
    """``core.choose`` with the own paths driven slower: they join the set only where the scorer's
    first choice was a braking fallback or the tie-break, and then the choice keeps the hard rule
    (a slower path or an escape that keeps it), never a colliding plan."""
    scene = case["scene"]
    ctx = context.ScoringContext.from_scene(scene)
    speed = scene.ego.speed_mps
    own = fts.propose(ctx, speed, LANE_WIDTH_M, profiles=case["profiles"])
    escapes = fts.propose_escapes(ctx, speed, LANE_WIDTH_M) if case["escapes"] else own[:0]
    fallbacks = fts.propose(ctx, speed, LANE_WIDTH_M, profiles=fts.SAFETY_PROFILES)

    class Proposer:
        escape_count, fallback_count = len(escapes), len(fallbacks)
        escape_side = case["escape_side"] if len(escapes) else 0
        slower_paces_mps2 = DIFFUSION_SLOWER_PACES

    proposed = np.concatenate([own, escapes, fallbacks])
    weights = W.apply(W.BASE_WEIGHTS, case["adjustments"])
    choice = choose(proposed, ctx, Proposer, weights, case["style"])
    first = choose(proposed, ctx, type("Plain", (Proposer,), {"slower_paces_mps2": ()}), weights, case["style"])
    n_slower = choice.n_variants - choice.n_style_variants
    event("slower paths added" if n_slower else "none added")
    if not n_slower:
        assert choice.result.selected == first.result.selected
        return
    assert needs_slower_paths(first.result, len(first.candidates), len(escapes), len(fallbacks))
    assert n_slower == len(own)
    begin = len(own) + choice.n_style_variants
    block = choice.candidates[begin:begin + n_slower]
    assert any(np.allclose(block, pace_variants(own, max(ctx.speed_max_mps, speed), (-p,)))
               for p in DIFFUSION_SLOWER_PACES)
    selected = choice.result.selected
    assert collision.collision_check(choice.candidates[selected:selected + 1], ctx).c_coll[0] == 0 \
        or choice.result.costs["c_coll"][selected] == 0  # an escape is judged at its leaving margin
    event("a slower path taken" if begin <= selected < begin + n_slower else "an escape taken")
