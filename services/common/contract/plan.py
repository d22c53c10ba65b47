"""What the planner publishes: every cycle's candidates, costs and choice (:class:`PlanMessage`),
and the weights in force on request (:class:`WeightsInForce`).
"""

from __future__ import annotations

import msgspec

from services.common.contract.checks import check_finite, check_points, check_weights

class PlanMessage(msgspec.Struct, frozen=True):
    """One planner cycle (10 Hz): every candidate, its cost breakdown and the choice.

    ``candidates``: (n_anchors, T, 2) ego frame of ``step``, metres, points every ``dt_s``.
    ``costs``: per cost term (``c_coll``, ``c_lat``, …, and ``C_total``) one value per
    candidate. ``weights``: the scorer weights used. ``cycle_latency_ms``: scene received →
    control published, wall clock (in real-time mode, where the control does not wait for the
    plan: the planning worker's propose + score + track of that scene). ``fallback_count``: the last that many candidates are the
    proposer's fallbacks (braking members appended to a learned set; 0 for FTS). ``escape_count``:
    the that many candidates before the fallbacks are its escapes (MOBIL-gated lane changes).
    ``back_off``: the ego executed a back-off this cycle (``planner.backoff``: straight backwards,
    away from a car reversing into it), not candidate ``selected``.
    """

    step: int
    sim_time_s: float
    candidates: list[list[tuple[float, float]]]
    costs: dict[str, list[float]]
    selected: int
    weights: dict[str, float]
    style: str
    cycle_latency_ms: float
    planner: str
    dt_s: float = 0.5
    fallback_count: int = 0
    escape_count: int = 0
    back_off: bool = False
    #: the sampler setting of this cycle (``planner.realtime.level_name``, e.g. "ddim-10x8"; "" for FTS)
    sampler: str = ""
    #: the planner runs a faster sampler than configured because the configured one could not keep up
    degraded: bool = False
    #: the target speed of the style in force (m/s, ``planner.style_costs.target_speed``); 0: no style
    target_speed_mps: float = 0.0
    #: what the planner turned away since it started, by reason: weight updates by the style gate's
    #: codes (``stale_seq``, ``seq_jump``, …) and samples that failed to decode (``<topic> <drop kind>``)
    refused: dict[str, int] = msgspec.field(default_factory=dict)

    def __post_init__(self) -> None:
        check_finite("PlanMessage", self.sim_time_s, self.cycle_latency_ms, self.dt_s, self.target_speed_mps)
        if self.target_speed_mps < 0:
            raise ValueError(f"PlanMessage.target_speed_mps must be >= 0, got {self.target_speed_mps}")
        n = len(self.candidates)
        if n == 0:
            raise ValueError("PlanMessage needs at least one candidate")
        for points in self.candidates:
            if not points:
                raise ValueError("PlanMessage candidate has no points")
            check_points("PlanMessage candidate", points)
        if not 0 <= self.selected < n:
            raise ValueError(f"PlanMessage.selected {self.selected} out of range 0..{n - 1}")
        if not 0 <= self.fallback_count < n:
            raise ValueError(f"PlanMessage.fallback_count {self.fallback_count} out of range 0..{n - 1}")
        if not 0 <= self.escape_count < n - self.fallback_count:
            raise ValueError(f"PlanMessage.escape_count {self.escape_count} out of range "
                             f"0..{n - self.fallback_count - 1}")
        if "C_total" not in self.costs:
            raise ValueError("PlanMessage.costs must include C_total")
        for term, values in self.costs.items():
            if len(values) != n:
                raise ValueError(
                    f"PlanMessage.costs[{term!r}] has {len(values)} values for {n} candidates"
                )
            check_finite(f"PlanMessage.costs[{term!r}]", *values)
        check_weights("PlanMessage", self.weights)
        if self.dt_s <= 0:
            raise ValueError("PlanMessage.dt_s must be positive")


class WeightsInForce(msgspec.Struct, frozen=True):
    """The weights the planner applies now (planner queryable ``planner/weights``).

    ``seq``/``style`` of the update in force; ``seq == -1`` and ``style == ""`` mean base
    weights. ``age_s``: sim seconds since that update arrived, None when at base weights.
    """

    weights: dict[str, float]
    style: str
    seq: int
    age_s: float | None = None

    def __post_init__(self) -> None:
        check_weights("WeightsInForce", self.weights)
        if self.age_s is not None:
            check_finite("WeightsInForce.age_s", self.age_s)
