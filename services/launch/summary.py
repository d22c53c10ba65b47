"""The end of a `comdrive up` run: each finished episode's figures (the keys of `comdrive eval`),
the run's summary (written as JSON whatever the ending) and what is printed of it."""

from __future__ import annotations

import collections
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.common.contract.plan import PlanMessage
from services.common.contract.scene import EpisodeSummary, SceneState
from services.common.contract.style import StyleDecision, StyleStatus
from services.launch import secure_run
from services.planner.candidates import selected_kind
from services.viz.segments import segment_files


@dataclass
class Outcome:
    """What a run gathered: the finished episodes, how it ended, and the bus's last word."""

    reports: list[dict] = field(default_factory=list)  # per episode, :func:`episode_report`
    latencies: list[float] = field(default_factory=list)  # every plan's cycle latency (ms)
    ages: dict[str, list[float]] = field(default_factory=lambda: {"control_age_ms": [], "plan_age_s": []})
    failure: str | None = None  # the required service that stopped the run, in a sentence
    interrupted: bool = False  # Ctrl-C, SIGTERM
    decisions: list[StyleDecision] = field(default_factory=list)
    style_status: StyleStatus | None = None
    dropped: int = 0  # messages the launcher's subscribers dropped
    dropped_by_key: dict = field(default_factory=dict)
    planner_refused: dict[str, int] = field(default_factory=dict)
    lost: list[dict] = field(default_factory=list)  # optional services that exited

    @property
    def end_reason(self) -> str:
        if self.failure is not None:
            return self.failure
        return "interrupted" if self.interrupted else "completed"


def episode_report(
    scenes: list[SceneState], plans: list[PlanMessage], summary: EpisodeSummary, reference: bool
) -> dict:
    """Per-episode figures with the same keys as `comdrive eval`."""
    from services.eval.metrics import percentiles
    from services.eval.closed_loop import EpisodeRecord, run_episode, summarise_episode

    record = EpisodeRecord(
        scenario=summary.scenario, seed=summary.seed, planner=plans[0].planner if plans else "?",
        dt_s=scenes[1].sim_time_s - scenes[0].sim_time_s if len(scenes) > 1 else 0.1,
    )
    for scene in scenes:
        record.add_scene(scene)
    record.steps = summary.steps
    record.plans = [np.asarray(p.candidates[p.selected], dtype=float) for p in plans]
    record.latencies_ms = [p.cycle_latency_ms for p in plans]
    record.styles = [p.style or None for p in plans]
    record.fallbacks = sum(selected_kind(p) == "fallback" for p in plans)
    record.escapes = sum(selected_kind(p) == "escape" for p in plans)
    ref = None
    if reference:  # the expert on the same seed, for as long as this episode ran
        from services.sim.scenarios import get_scenario

        scenario = get_scenario(summary.scenario, duration=max(round(summary.sim_time_s, 1), 1.0))
        ref = run_episode(scenario, summary.seed, "expert")
    out = summarise_episode(record, ref)
    out["deadline_misses"] = summary.deadline_misses
    out["end_reason"] = summary.reason
    # real time: how old each control and the plan it followed were, and the planner's samplers
    out["control_age_ms"] = percentiles(summary.control_age_ms)
    out["plan_age_s"] = percentiles(summary.plan_age_s)
    out["stale_plans"] = summary.stale_plans
    out["sim_overruns"] = summary.sim_overruns
    out["samplers"] = dict(collections.Counter(p.sampler for p in plans if p.sampler))
    out["degraded_plans"] = sum(p.degraded for p in plans)
    out["refused"] = dict(summary.refused)
    return out


def _lost_line(entry: dict) -> str:
    when = f"t={entry['sim_time_s']:.1f}s (seed {entry['seed']})" if entry["sim_time_s"] is not None else "before the first scene"
    line = f"lost: {entry['service']} exited with code {entry['exit_code']} at {when}"
    if entry.get("base_weights_after_s") is not None:
        line += f"; base weights from t={entry['base_weights_from_sim_time_s']:.1f}s ({entry['base_weights_after_s']:.1f} s later)"
    return line


def style_summary(decisions: list[StyleDecision]) -> dict:
    rejections = collections.Counter(d.rejection_reason.split(":")[0] for d in decisions if not d.accepted)
    styles = collections.Counter(d.style for d in decisions if d.accepted)
    return {
        "style_decisions": [
            {
                "sim_time_s": d.sim_time_s,
                "style": d.style,
                "accepted": d.accepted,
                "held": d.held,
                "adjustments": [{"weight": a.weight, "level": a.level, "factor": a.factor} for a in d.adjustments],
                "rejection_reason": d.rejection_reason,
                "latency_s": d.latency_s,
            }
            for d in decisions
        ],
        "style_accepted": sum(d.accepted for d in decisions),
        "style_held": sum(d.held for d in decisions),
        "style_styles": dict(styles),
        "style_rejections": dict(rejections),
    }


def style_table(summary: dict) -> str:
    lines = ["style decisions:"]
    for d in summary["style_decisions"]:
        adj = ", ".join(f"{a['weight']}×{a['factor']:g}({a['level']})" for a in d["adjustments"])
        verdict = d["style"] + (f"  [{adj}]" if adj else "") if d["accepted"] else f"REJECTED: {d['rejection_reason']}"
        if d.get("held"):
            verdict += "  (held: the style in force stays until the next answer confirms the switch)"
        lines.append(f"  t={d['sim_time_s']:5.1f}s  {verdict}")
    if "style_ticks_skipped" in summary:
        lines.append(f"  ticks skipped (request in flight): {summary['style_ticks_skipped']}")
    if summary.get("style_preference"):
        lines.append(f"  passenger's preference: {summary['style_preference']!r}")
    effect = summary.get("style_effect") or {}
    if effect:
        lines.append("what each style in force drove like (share of the time, mean speed, mean headway):")
        for style, fig in effect.items():
            thw = fig["time_headway_s_mean"]
            lines.append(f"  {style:<12} {100 * fig['share']:5.1f} %  {fig['mean_speed_mps']:5.2f} m/s  "
                         + ("no leader" if thw is None or thw != thw else f"{thw:4.2f} s"))
    return "\n".join(lines)


def summarise(outcome: Outcome, scenario: str, planner: str, episodes: int, recording: Path | None,
              run_dir: Path, bus_report: dict) -> dict:
    """The run's summary: the figures of `comdrive eval` over the finished episodes, and how the
    run went (complete or why not, real-time figures, services lost, the bus, the style)."""
    from services.eval.closed_loop import aggregate, merge_style_effects
    from services.eval.metrics import percentiles

    reports = outcome.reports
    trust_report = secure_run.refusals(reports, outcome.planner_refused, outcome.dropped_by_key)
    if trust_report["tampered"]:  # a run somebody tampered with never reports a success
        for report in reports:
            report["success"] = False
    summary = aggregate(scenario, planner, reports, outcome.latencies)
    summary["complete"] = outcome.failure is None and not outcome.interrupted and len(reports) >= episodes
    summary["end_reason"] = outcome.end_reason
    summary["episodes_requested"] = episodes
    summary["deadline_misses"] = sum(r["deadline_misses"] for r in reports)
    summary["stale_plans"] = sum(r["stale_plans"] for r in reports)
    summary["sim_overruns"] = sum(r["sim_overruns"] for r in reports)
    summary["control_age_ms"] = percentiles(outcome.ages["control_age_ms"])
    summary["plan_age_s"] = percentiles(outcome.ages["plan_age_s"])
    summary["samplers"] = dict(sum((collections.Counter(r["samplers"]) for r in reports), collections.Counter()))
    summary["services_lost"] = outcome.lost
    summary["recording"] = str(recording) if recording else None
    summary["recording_segments"] = [str(p) for p in (segment_files(recording) if recording else [])]
    summary["run_dir"] = str(run_dir)
    summary["bus_messages_dropped"] = outcome.dropped
    summary["bus"] = bus_report
    summary.update(trust_report)
    summary.update(style_summary(outcome.decisions))
    summary["style_effect"] = merge_style_effects(reports)
    if outcome.style_status is not None:
        summary["style_ticks"] = outcome.style_status.ticks
        summary["style_ticks_skipped"] = outcome.style_status.skipped
        summary["style_requests_abandoned"] = outcome.style_status.abandoned
        summary["style_switches"] = outcome.style_status.switches
        summary["style_preference"] = outcome.style_status.preference
    return summary


def print_summary(summary: dict, outcome: Outcome, out: Path, with_style: bool) -> int:
    """Print the run's end: the table, the trust line, the style decisions (``with_style``), the
    services lost and where everything is; on a failure or an interruption, what happened and
    where the logs are (stderr). The exit code: 0, 1 (a service failed) or 130 (interrupted)."""
    from services.common.table import table
    from services.eval.report import EVAL_COLUMNS

    if outcome.failure is not None or outcome.interrupted:
        what = "interrupted; stopped all services" if outcome.failure is None else outcome.failure
        print(f"comdrive up: {what}", file=sys.stderr)
        print(f"logs: {summary['run_dir']}/", file=sys.stderr)
        print(f"partial summary ({len(outcome.reports)} of {summary['episodes_requested']} episodes finished): {out}",
              file=sys.stderr)
        return 1 if outcome.failure is not None else 130
    print(table([summary], EVAL_COLUMNS))
    print(secure_run.trust_line(summary))
    if with_style:
        print(style_table(summary))
    for entry in outcome.lost:
        print(_lost_line(entry))
    print(f"summary: {out}")
    if summary["recording"]:
        recording, segments = Path(summary["recording"]), summary["recording_segments"]
        if len(segments) > 1:
            pattern = recording.with_name(f"{recording.stem}*{recording.suffix}")
            print(f"recording: {len(segments)} segments {pattern}  (open with: rerun {' '.join(segments)})")
        else:
            print(f"recording: {recording}  (open with: rerun {recording})")
    return 0
