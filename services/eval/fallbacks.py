"""Why the learned candidates are not the ones driving: a per-cycle diagnosis of the diffusion planner.

In a cycle where the planning cycle takes a braking fallback or the start member
(:class:`~services.planner.core.CycleResult` ``fallback`` / ``start``), none of the model's own
candidates kept the hard rule (``collision.collision_check``) at the full margin nor at the
narrower one (``MARGIN_TIERS``). :func:`diagnose` says, from the same candidates and the same
:class:`~services.planner.context.ScoringContext`:

* **which rule** rejects each model candidate first (the earliest violating waypoint's kind:
  agent margin, bare contact, off-road, road-edge margin, reversing, turning circle), and the
  cycle's cause: the kind that rejects most of them;
* **how far the best one misses**: the model candidate with the latest first violation; its
  first violating time, and, where the agent margin is what it breaks, the largest time gap of
  the margin (``GAPS_S``, 2 m standing gap kept) it would keep; and whether any candidate of the
  cycle, the braking fallbacks too, kept the rule (where none did, the scene breaks it already);
  and the smallest extra deceleration at which one of the model's paths, driven slower along the
  same geometry (``style_costs.pace_variants``), would keep it;
* **the scene**: the ego's speed band, the leader's time headway band in the ego's lane, and
  whether a car is beside the ego (within a car length, in a neighbouring lane).

Nothing here runs on the planner's 10 Hz path: :class:`DiagnosedCycle` re-checks the candidates
after a cycle that fell back, in the evaluation only (``comdrive bench fallbacks``).
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np

from services.planner.collision import MARGIN_TIERS, Margin, collision_check, lane_headings, margin_hits
from services.planner.context import DT_S, ScoringContext
from services.planner.core import CycleResult, PlanningCycle
from services.planner.scorer import frenet
from services.planner.style_costs import pace_variants

#: The rules of the hard rule, in the order a tie at one waypoint is named (the bare contact first).
RULES: tuple[str, ...] = ("contact", "margin", "offroad", "edge", "reverse", "tight_turn")
#: Time gaps (s) of the agent margin tried for the best candidate, widest first (the full margin's is
#: ``MARGIN_TIERS[0].time_gap_s``).
GAPS_S: tuple[float, ...] = (1.0, 0.75, 0.5, 0.25, 0.0)
#: Extra decelerations (m/s²) at which the model's paths are tried at a slower pace, smallest first.
SLOWER_MPS2: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
SPEED_BANDS = ((1.0, "standstill <1 m/s"), (8.0, "slow 1-8 m/s"), (18.0, "medium 8-18 m/s"),
               (np.inf, "fast >=18 m/s"))
HEADWAY_BANDS = ((1.0, "leader <1 s"), (2.0, "leader 1-2 s"), (np.inf, "leader >=2 s"))


@dataclasses.dataclass
class Diagnosis:
    """One cycle without a learned plan."""

    step: int
    chosen: str  # "fallback" | "start"
    cause: str  # the rule that rejects most model candidates first (RULES; "none": most keep them all)
    first_rules: dict[str, int]  # model candidates per first-violated rule
    best_first_violation_s: float  # the best model candidate's first violating waypoint time
    best_rule: str  # the rule it breaks there
    best_free_gap_s: float | None  # the widest GAPS_S margin it keeps towards the agents; None: not the margin
    #: Whether any candidate of the cycle (the fallbacks too) kept the hard rule: False where the
    #: scene itself breaks it (a car already inside the margin), whatever the plan.
    any_kept: bool
    #: The smallest extra deceleration (SLOWER_MPS2, m/s²) at which one of the model's paths, driven
    #: slower along the same geometry, keeps the hard rule at the full margin; None: none does.
    slower_keeps_mps2: float | None
    speed_band: str
    headway_band: str
    car_beside: bool


def _band(value: float, bands) -> str:
    return next(name for top, name in bands if value < top or top == np.inf)


def _leader_headway_s(ctx: ScoringContext) -> float:
    """Time headway (s) to the nearest agent ahead in the ego's lane, bumper to bumper; inf without one."""
    if not len(ctx.agents_pos):
        return np.inf
    x, y = ctx.agents_pos[:, 0], ctx.agents_pos[:, 1]
    ahead = (x > 0) & (np.abs(y) < 0.5 * ctx.lane_width_m)
    if not ahead.any():
        return np.inf
    k = int(np.argmin(np.where(ahead, x, np.inf)))
    gap = x[k] - 0.5 * (ctx.ego_length_m + ctx.agents_length[k])
    return max(gap, 0.0) / max(ctx.ego_speed_mps, 0.1)


def _car_beside(ctx: ScoringContext) -> bool:
    if not len(ctx.agents_pos):
        return False
    x, y = ctx.agents_pos[:, 0], np.abs(ctx.agents_pos[:, 1])
    return bool(((np.abs(x) < ctx.ego_length_m) & (y >= 0.5 * ctx.lane_width_m) & (y < 1.5 * ctx.lane_width_m)).any())


def _free_gap_s(points: np.ndarray, ctx: ScoringContext, dt_s: float) -> float | None:
    """The widest time gap in GAPS_S at which the agent margin of candidate ``points`` (1, T, 2)
    holds (the full margin's standing gap kept); None where even 0 s does not."""
    check = collision_check(points, ctx, dt_s)
    lane_heading = lane_headings(points, ctx.reference) if ctx.lanes else None
    for gap in GAPS_S:
        margin = Margin(MARGIN_TIERS[0].d0_m, gap)
        if not margin_hits(points, ctx, check.poses, lane_heading, margin, dt_s).any():
            return gap
    return None


def _slower_keeps_mps2(model: np.ndarray, ctx: ScoringContext, dt_s: float) -> float | None:
    """The smallest of SLOWER_MPS2 at which a model path at that slower pace keeps the hard rule."""
    cap = max(ctx.speed_max_mps, ctx.ego_speed_mps)
    for slower in SLOWER_MPS2:
        variants = pace_variants(model, cap, (-slower,), dt_s)
        if (collision_check(variants, ctx, dt_s).c_coll == 0).any():
            return slower
    return None


def diagnose(candidates: np.ndarray, n_model: int, ctx: ScoringContext, step: int, chosen: str,
             any_kept: bool, dt_s: float = DT_S) -> Diagnosis:
    """The :class:`Diagnosis` of a cycle whose first ``n_model`` candidates are the model's own;
    ``any_kept``: whether any of its candidates kept the hard rule (the scorer's ``c_coll``)."""
    model = np.asarray(candidates[:n_model], dtype=float)
    check = collision_check(model, ctx, dt_s, frenet(model, ctx.reference))
    kinds = np.stack([check.contact, check.margin_hit & ~check.contact, check.offroad, check.edge_hit,
                      check.reverse, check.tight_turn])  # (R, N, T)
    any_kind = kinds.any(axis=0)  # (N, T)
    first_t = np.where(any_kind.any(axis=1), np.argmax(any_kind, axis=1), model.shape[1])  # (N,)
    first_rules: collections.Counter[str] = collections.Counter()
    rule_of = []
    for i, t in enumerate(first_t):
        if t >= model.shape[1]:
            rule_of.append("none")
        else:
            rule_of.append(RULES[int(np.argmax(kinds[:, i, t]))])
        first_rules[rule_of[-1]] += 1
    best = int(np.argmax(first_t))
    best_rule = rule_of[best]
    named = (*RULES, "none")
    cause = max(named, key=lambda r: (first_rules[r], -named.index(r)))
    free_gap = _free_gap_s(model[best:best + 1], ctx, dt_s) if best_rule == "margin" else None
    return Diagnosis(step=step, chosen=chosen, cause=cause, first_rules=dict(first_rules),
                     best_first_violation_s=float(dt_s * (first_t[best] + 1)), best_rule=best_rule,
                     best_free_gap_s=free_gap, any_kept=any_kept,
                     slower_keeps_mps2=_slower_keeps_mps2(model, ctx, dt_s), **dict(zip(("speed_band", "headway_band", "car_beside"),
                                                          scene_bands(ctx))))


def scene_bands(ctx: ScoringContext) -> tuple[str, str, bool]:
    """(speed band, leader headway band, a car beside) of a cycle's scene."""
    return _band(ctx.ego_speed_mps, SPEED_BANDS), _band(_leader_headway_s(ctx), HEADWAY_BANDS), _car_beside(ctx)


class DiagnosedCycle(PlanningCycle):
    """A :class:`PlanningCycle` that keeps every cycle's scene bands (``bands``) and diagnoses every
    cycle taking a fallback or the start member (``diagnoses``); the cycle's result is the plain
    cycle's."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.diagnoses: list[Diagnosis] = []
        self.bands: list[tuple[str, str, bool]] = []

    def run(self, scene, weights=None, style=None) -> CycleResult:
        result = super().run(scene, weights, style)
        ctx = result.ctx
        self.bands.append(scene_bands(ctx))
        if result.fallback or result.start:
            n_model = getattr(self.proposer, "n_anchors", 0)
            self.diagnoses.append(diagnose(result.candidates, n_model, ctx, scene.step,
                                           "start" if result.start else "fallback",
                                           bool((result.result.costs["c_coll"] == 0).any())))
        return result
