"""`comdrive bench style-authority`: the same seeds driven under each style regime, side by side.

Regimes (``services.eval.style_authority``): ``base`` (base weights, no style), ``aggressive`` /
``conservative`` (the extreme updates forced for whole episodes) and backend URLs (the style stream
on). Prints one table row per planner × scenario × regime (each figure with its 95 % interval),
each regime against base as paired differences on the same seeds, and, where both forced regimes
ran, the ratios the style's authority is judged by.
"""

from __future__ import annotations

import sys
import time

from services.eval import style_authority
from services.common.executors import ExecutorError
from services.eval.closed_loop import PLANNERS, cycle_builder, episode_executor, evaluate
from services.sim.scenarios import SCENARIOS

SEED_START = 1000


def run_style_authority(planners: list[str], scenarios: list[str], regimes: list[str], seeds: int,
                        workers: int = 1, seed_start: int = SEED_START, executor: str = "local",
                        ray_address: str | None = None, stream_options: dict | None = None) -> dict:
    """Every planner × scenario × regime on seeds ``seed_start …``; rows, ratios and the reports.
    ``stream_options``: the stream regimes' ``switch_after`` / ``min_dwell_s`` (default: the stream's)."""
    for planner in planners:
        if planner not in PLANNERS or planner == "expert":
            raise SystemExit(f"comdrive bench style-authority: unknown planner {planner!r}; valid: "
                             f"{', '.join(p for p in PLANNERS if p != 'expert')}")
    for scenario in scenarios:
        if scenario not in SCENARIOS:
            raise SystemExit(f"comdrive bench style-authority: unknown scenario {scenario!r}; valid: "
                             f"{', '.join(SCENARIOS)}")
    if seeds < 1 or workers < 1:
        raise SystemExit("comdrive bench style-authority: --seeds and --workers must be >= 1")
    try:
        hooks = {regime: style_authority.hook_factory(regime, **(stream_options or {})) for regime in regimes}
    except ValueError as err:
        raise SystemExit(f"comdrive bench style-authority: {err}") from None
    seed_list = list(range(seed_start, seed_start + seeds))
    rows, reports = [], []
    try:
        pool = episode_executor(workers, executor, ray_address)
    except ExecutorError as err:
        raise SystemExit(f"comdrive bench style-authority: {err}") from None
    t0 = time.monotonic()
    try:
        for planner in planners:
            cycle = cycle_builder(planner)
            for scenario in scenarios:
                for regime in regimes:
                    report = evaluate(scenario, planner, seed_list, style_hook_factory=hooks[regime],
                                      cycle_factory=cycle, pool=pool)
                    report["regime"] = regime
                    reports.append(report)
                    rows.append(style_authority.row(planner, scenario, regime, report))
                    print(f"[{time.monotonic() - t0:6.0f} s] {planner} {scenario} {regime}: "
                          f"speed {rows[-1]['mean_speed_mps']:.2f} m/s, "
                          f"headway {rows[-1]['time_headway_s_mean']:.2f} s, comfort "
                          f"{rows[-1]['comfort_rate_executed']:.3f}, collisions {rows[-1]['collisions']}",
                          file=sys.stderr, flush=True)
    finally:
        if pool is not None:
            pool.shutdown()
    return {"seeds": seed_list, "rows": rows, "paired": style_authority.against_base(reports),
            "ratios": style_authority.ratios(rows), "contexts": style_authority.context_rows(reports),
            "switching": [{"planner": r["planner"], "scenario": r["scenario"], "regime": r["regime"],
                           **r["switching"]} for r in reports if r.get("switching")],
            "reports": reports}


def print_report(result: dict) -> None:
    print(style_authority.format_table(result["rows"]))
    if result.get("paired"):
        print("\nEach regime − its baseline (base, else the first regime listed) on the same seeds, 95 % bootstrap intervals:")
        print(style_authority.format_paired(result["paired"]))
    if result.get("contexts"):
        print("\nPer part of the road (context), 95 % intervals:")
        print(style_authority.format_contexts(result["contexts"]))
    for s in result.get("switching", []):
        print(f"{s['planner']} {s['scenario']} {s['regime']}: {s['switches_per_30s']:.2f} style switches per 30 s "
              f"({s['style_switches']} in {s['episodes']} episodes); RMS jerk over the 2 s after a switch "
              f"{s['rms_jerk_after_switch_mps3']:.2f} vs {s['rms_jerk_rest_mps3']:.2f} m/s³ the rest "
              f"({s['after_switch_over_rest']:.2f}x)")
        if "context_changes" in s:
            print(f"  the style followed {100 * s['style_follows_within_10s']:.0f} % of the {s['context_changes']} changes "
                  f"of context within 10 s (median {s['context_lag_s_median']:.1f} s)")
    for r in result["ratios"]:
        line = (f"{r['planner']} {r['scenario']}: aggressive/conservative speed "
                f"{r['speed_ratio_aggressive_over_conservative']:.3f}x, conservative headway "
                f"{r['headway_gain_conservative_s']:+.2f} s over aggressive")
        if "comfort_conservative_minus_base" in r:
            line += f", conservative comfort {r['comfort_conservative_minus_base']:+.3f} vs base"
        print(line)
