"""One planning cycle: propose candidates → score them (DATS) → track the winner.

Both the planner service and the in-process evaluation runner call :class:`PlanningCycle`,
so the bus path and the in-process path run the very same code.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from typing import TYPE_CHECKING, Protocol

import numpy as np

from services.common.contract.scene import Control, SceneState
from services.planner.candidates import candidate_kind
from services.planner import fts
from services.planner.backoff import back_off_plan
from services.planner.collision import collision_check
from services.planner.context import ScoringContext
from services.planner.scorer import ScoreResult, score
from services.planner.style_costs import pace_variants
from services.planner.tracker import TrackerConfig, track

if TYPE_CHECKING:  # the diffusion proposer imports torch: only when a diffusion planner is made
    from services.planner.diffusion_proposer import SamplingOptions


class Proposer(Protocol):
    """Makes candidate trajectories (N, 6, 2), ego frame, for one scene."""

    name: str
    #: The last ``fallback_count`` candidates are fallbacks (braking members): the scorer takes
    #: one only when every other candidate collides.
    fallback_count: int
    #: The ``escape_count`` candidates before the fallbacks are escapes (lane changes): the scorer
    #: takes one only where MOBIL wants its lane change (``scorer.escapes_wanted``).
    escape_count: int
    #: The side (-1 / +1) of an escape lane change under way, 0 if none: MOBIL lets it finish.
    escape_side: int
    #: The last ``start_count`` own candidates of the set last proposed are start members
    #: (``fts.start_members``, a learned set near standstill); 0 for the others.
    start_count: int
    #: Slower paces (m/s², gentlest first) at which the own candidates are offered again along their
    #: own paths when none of them keeps the hard rule (:func:`with_slower_paths`); () for none.
    slower_paces_mps2: tuple[float, ...]

    def reset(self) -> None: ...

    def propose(self, scene: SceneState, ctx: ScoringContext) -> np.ndarray: ...

    def observe_selected(self, scene: SceneState, plan: np.ndarray, index: int | None = None) -> None:
        """Told which plan was executed (history for temporally consistent planners): candidate
        ``index`` of this cycle's set, or None for a plan that is none of them (their mean)."""


class FixedTrajectorySet:
    """The FTS proposer (paper's ablation)."""

    name = "fts"
    fallback_count = 0
    escape_count = 0
    escape_side = 0
    start_count = 0
    slower_paces_mps2: tuple[float, ...] = ()  # its own set holds the braking profiles

    def reset(self) -> None:
        pass

    def propose(self, scene: SceneState, ctx: ScoringContext) -> np.ndarray:
        return fts.propose(ctx, scene.ego.speed_mps, lane_width_m=fts.ego_lane_width(scene))

    def observe_selected(self, scene: SceneState, plan: np.ndarray, index: int | None = None) -> None:
        pass


@dataclasses.dataclass
class CycleResult:
    candidates: np.ndarray  # (N, 6, 2) ego frame
    result: ScoreResult
    plan: np.ndarray  # (6, 2) the selected candidate (or the average, see average_candidates)
    control: Control
    latency_ms: float
    fallback: bool = False  # the selected candidate is one of the proposer's fallbacks
    escape: bool = False  # the selected candidate is one of the proposer's escapes
    back_off: bool = False  # the plan is a back-off (``backoff.back_off_plan``), not the selected candidate
    pace_variant: bool = False  # the selected candidate is a pace variant of an own one (a style in force)
    slower: bool = False  # the selected candidate is an own one's path driven slower (``with_slower_paths``)
    start: bool = False  # the selected candidate is the proposer's start member (``fts.start_members``)
    ctx: ScoringContext | None = None  # what the cycle scored against (the scene in the ego frame)


class PlanningCycle:
    """Proposer + scorer + tracker, with the weights and style currently in force."""

    def __init__(
        self,
        proposer: Proposer,
        tracker: TrackerConfig | None = None,
        average_candidates: bool = False,
    ) -> None:
        self.proposer = proposer
        self.tracker = tracker or TrackerConfig()
        self.average_candidates = average_candidates  # the paper's "DDIM Avg." ablation

    def reset(self) -> None:
        self.proposer.reset()

    def run(
        self,
        scene: SceneState,
        weights: Mapping[str, float] | None = None,
        style: str | None = None,
    ) -> CycleResult:
        start = time.perf_counter()
        ctx = ScoringContext.from_scene(scene)
        proposed = self.proposer.propose(scene, ctx)
        choice = choose(proposed, ctx, self.proposer, weights, style)
        candidates, result, n_variants = choice.candidates, choice.result, choice.n_variants
        plan, index, backwards = executed_plan(scene, candidates, result.selected, self.average_candidates)
        control = track(plan, scene.ego.speed_mps, step=scene.step, config=self.tracker,
                        accel_now_mps2=scene.ego.accel_mps2, yaw_rate_now_radps=scene.ego.yaw_rate_radps,
                        reverse=backwards)
        own_index = proposed_index(index, len(proposed), n_variants, self.proposer.escape_count,
                                   self.proposer.fallback_count)
        n_own = len(proposed) - self.proposer.escape_count - self.proposer.fallback_count
        starting = own_index is not None and n_own - self.proposer.start_count <= own_index < n_own
        self.proposer.observe_selected(scene, plan, own_index)
        latency_ms = (time.perf_counter() - start) * 1000.0
        kind = None if index is None else candidate_kind(
            index, len(candidates), self.proposer.escape_count, self.proposer.fallback_count)
        variant = kind == "own" and index >= n_own
        return CycleResult(candidates, result, plan, control, latency_ms, fallback=kind == "fallback",
                           escape=kind == "escape", back_off=backwards,
                           pace_variant=variant and index < n_own + choice.n_style_variants,
                           slower=variant and index >= n_own + choice.n_style_variants, start=starting, ctx=ctx)


@dataclasses.dataclass(frozen=True)
class Choice:
    """What DATS chose from a proposer's set: the candidates it scored (N, 6, 2) (the proposer's
    own, their pace variants, any slower paths, then the escapes and fallbacks), the score, and how
    many of the own candidates are variants: ``n_variants`` in all, the first ``n_style_variants``
    of them a style's (``with_pace_variants``), the rest slower paths (``with_slower_paths``)."""

    candidates: np.ndarray
    result: ScoreResult
    n_style_variants: int
    n_variants: int


def choose(proposed: np.ndarray, ctx: ScoringContext, proposer: Proposer,
           weights: Mapping[str, float] | None = None, style: str | None = None) -> Choice:
    """Score the proposer's set ``proposed`` (N, 6, 2): with a style's pace variants, and, where no
    own candidate keeps the hard rule, with the own paths driven slower. The planning cycle and
    the open-loop evaluation both choose through here."""
    candidates, n_style = with_pace_variants(proposed, ctx, style, proposer.escape_count, proposer.fallback_count)
    result = score(candidates, ctx, weights, style, fallback_count=proposer.fallback_count,
                   escape_count=proposer.escape_count, escape_side=proposer.escape_side, variant_count=n_style)
    n_variants = n_style
    if proposer.slower_paces_mps2 and needs_slower_paths(result, len(candidates), proposer.escape_count,
                                                         proposer.fallback_count):
        candidates, n_variants, result = with_slower_paths(proposed, candidates, n_style, result, ctx, proposer,
                                                           weights, style)
    return Choice(candidates, result, n_style, n_variants)


def needs_slower_paths(result: ScoreResult, n: int, escape_count: int, fallback_count: int) -> bool:
    """Whether the scorer's choice among ``n`` candidates is a braking fallback or, every candidate
    colliding, the tie-break: no own candidate kept the hard rule, at the full margin or a narrower
    tier, and no escape was taken."""
    if result.margin_tier:
        return False
    kind = candidate_kind(result.selected, n, escape_count, fallback_count)
    return kind == "fallback" or (kind == "own" and result.costs["c_coll"][result.selected] >= 1.0)


def with_slower_paths(proposed: np.ndarray, candidates: np.ndarray, n_variants: int, result: ScoreResult,
                      ctx: ScoringContext, proposer: Proposer, weights: Mapping[str, float] | None,
                      style: str | None) -> tuple[np.ndarray, int, ScoreResult]:
    """(candidates, variant count, score) with the own candidates' paths driven slower.

    At each of the proposer's ``slower_paces_mps2``, gentlest first, the proposer's own candidates
    are driven that much slower along their own paths (``style_costs.pace_variants``); at the first
    pace where one of them keeps the hard rule at the full margin, they join the own candidates
    (after any pace variants of a style, before the escapes) and the set is scored again: the
    cheapest free one is taken, ahead of the braking fallbacks. Where none does at any pace, the
    first ``candidates``, ``n_variants`` and ``result`` stand. *Why:* where the model's plans break
    the agent margin, they mostly close on the car ahead a little too fast; one of its own paths
    1 m/s² slower keeps the rule in most of those cycles, and eases off where a braking fallback
    leaves the model's path (docs/design/diffusion.md, "Slower paths")."""
    own = len(proposed) - proposer.escape_count - proposer.fallback_count
    split = own + n_variants  # the escapes and fallbacks begin here
    cap = max(ctx.speed_max_mps, ctx.ego_speed_mps)
    for pace in proposer.slower_paces_mps2:
        slower = pace_variants(proposed[:own], cap, (-pace,))
        if not (collision_check(slower, ctx).c_coll == 0).any():
            continue
        widened = np.concatenate([candidates[:split], slower, candidates[split:]], axis=0)
        rescored = score(widened, ctx, weights, style, fallback_count=proposer.fallback_count,
                         escape_count=proposer.escape_count, escape_side=proposer.escape_side,
                         variant_count=n_variants + len(slower))
        return widened, n_variants + len(slower), rescored
    return candidates, n_variants, result


def with_pace_variants(proposed: np.ndarray, ctx: ScoringContext, style: str | None, escape_count: int,
                       fallback_count: int) -> tuple[np.ndarray, int]:
    """(candidates, number of variants added): with a style in force, the own candidates, then their
    pace variants (``style_costs.pace_variants``), then the escapes and fallbacks; without one the
    proposer's set as it is."""
    if style is None:
        return proposed, 0
    own = len(proposed) - escape_count - fallback_count
    cap = max(ctx.speed_max_mps, ctx.ego_speed_mps)
    variants = pace_variants(proposed[:own], cap)
    return np.concatenate([proposed[:own], variants, proposed[own:]], axis=0), len(variants)


def proposed_index(index: int | None, n_proposed: int, n_variants: int, escape_count: int,
                   fallback_count: int) -> int | None:
    """Index in the proposer's own set of candidate ``index`` of :func:`with_pace_variants`' set:
    None for a pace variant (a plan that is none of the proposer's)."""
    if index is None or not n_variants:
        return index
    own = n_proposed - escape_count - fallback_count
    if index < own:
        return index
    if index < own + n_variants:
        return None
    return index - n_variants


def executed_plan(scene: SceneState, candidates: np.ndarray, selected: int,
                  average: bool = False) -> tuple[np.ndarray, int | None, bool]:
    """(plan, candidate index or None, backing off) of what a planning cycle executes: the
    back-off where a car ahead reverses into the stopped ego (``backoff.back_off_plan``), else the
    candidates' mean (``average``, the "DDIM Avg." ablation), else candidate ``selected``."""
    backwards = back_off_plan(scene)
    if backwards is not None:
        return backwards, None, True
    if average:
        return candidates.mean(axis=0), None, False
    return candidates[selected], selected, False


def make_proposer(name: str, options: SamplingOptions | None = None, **settings) -> Proposer:
    """Proposer by planner name; unknown names fail with the valid choices. For the diffusion
    planners, ``options`` says how to sample (default :class:`SamplingOptions`' defaults) and
    ``settings`` are the proposer's other arguments (``checkpoint``, ``seed``, ``threads``)."""
    if name == "fts":
        return FixedTrajectorySet()
    if name in ("diffusion", "diffusion-avg"):
        from services.planner.diffusion_proposer import DiffusionProposer, SamplingOptions

        options = options or SamplingOptions()
        if name == "diffusion-avg":  # the mean of the model's candidates only
            options = options.replace(safety_candidates=False)
        return DiffusionProposer(options=options, **settings)
    raise ValueError(f"unknown planner {name!r}; valid: fts, diffusion, diffusion-avg, expert")
