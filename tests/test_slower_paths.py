"""Where no own candidate keeps the hard rule, their own paths driven slower come before a braking
fallback (``core.with_slower_paths``); never at a pace where none keeps the rule, never where an
own candidate already does."""

import numpy as np

from services.common.contract.scene import EgoState
from services.planner import collision, fts
from services.planner.core import PlanningCycle, choose
from services.planner.style_costs import pace_variants
from tests.conftest import agent, make_scene, road_ctx, straight, straight_lanes

PACES = (0.5, 1.0, 2.0, 4.0)


class ThreePlans:
    """Three straight plans at 20, 20.5 and 21 m/s, then the braking fallbacks (as a learned set)."""

    name, escape_count, escape_side, start_count = "three", 0, 0, 0
    fallback_count = len(fts.SAFETY_PROFILES)

    def __init__(self, paces=PACES) -> None:
        self.slower_paces_mps2 = paces
        self.taken: int | None = -1

    def reset(self) -> None:
        pass

    def propose(self, scene, ctx) -> np.ndarray:
        own = np.stack([straight(20.0 + 0.5 * k) for k in range(3)])
        return np.concatenate([own, fts.propose(ctx, 20.0, profiles=fts.SAFETY_PROFILES)])

    def observe_selected(self, scene, plan, index=None) -> None:
        self.taken = index


def _closing_ctx():
    """A car 40 m ahead at 14 m/s: at their own pace every plan breaks the agent margin; 0.5 m/s²
    slower all still do, 1 m/s² slower the first two keep it."""
    return road_ctx(agents=[(40.0, 0.0, 14.0)], ego_speed=20.0)


def test_a_slower_own_path_is_taken_before_a_braking_fallback_at_the_gentlest_pace_that_keeps_the_rule():
    ctx = _closing_ctx()
    proposer = ThreePlans()
    proposed = proposer.propose(None, ctx)
    own = proposed[:3]
    assert (collision.collision_check(own, ctx).c_coll == 1).all()
    assert (collision.collision_check(pace_variants(own, 30.0, (-0.5,)), ctx).c_coll == 1).all()

    choice = choose(proposed, ctx, proposer)
    assert choice.n_style_variants == 0 and choice.n_variants == 3
    assert len(choice.candidates) == len(proposed) + 3
    selected = choice.result.selected
    assert 3 <= selected < 6  # one of the slower paths, not a fallback (the last three)
    np.testing.assert_allclose(choice.candidates[3:6], pace_variants(own, 30.0, (-1.0,)))
    assert choice.result.costs["c_coll"][selected] == 0.0
    np.testing.assert_array_equal(choice.candidates[6:], proposed[3:])  # the fallbacks stay last

    without = choose(proposed, ctx, ThreePlans(paces=()))
    assert without.n_variants == 0 and without.result.selected >= 3  # a braking fallback


def test_no_slower_paths_where_an_own_candidate_keeps_the_rule_or_none_can():
    proposer = ThreePlans()
    free_road = road_ctx(ego_speed=20.0)
    proposed = proposer.propose(None, free_road)
    assert choose(proposed, free_road, proposer).n_variants == 0
    stopped_ahead = road_ctx(agents=[(12.0, 0.0, 0.0)], ego_speed=20.0)  # no pace along the lane keeps it
    proposed = proposer.propose(None, stopped_ahead)
    choice = choose(proposed, stopped_ahead, proposer)
    assert choice.n_variants == 0 and len(choice.candidates) == len(proposed)


def test_the_cycle_reports_a_slower_path_and_gives_the_proposer_no_index_of_its_own():
    scene = make_scene(ego=EgoState(x_m=0.0, y_m=0.0, heading_rad=0.0, speed_mps=20.0),
                       agents=[agent(1, 40.0, 0.0, 14.0)],
                       lanes=straight_lanes(1, x0_m=-100.0, x1_m=600.0))
    proposer = ThreePlans()
    out = PlanningCycle(proposer).run(scene)
    assert out.slower and not out.fallback and not out.pace_variant
    assert proposer.taken is None  # a plan that is none of the proposer's
    plain = PlanningCycle(ThreePlans(paces=())).run(scene)
    assert plain.fallback and not plain.slower
