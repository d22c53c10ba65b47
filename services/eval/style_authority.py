"""Style authority: does a style decision change how the car drives? (``comdrive bench style-authority``)

Each regime runs the same planner on the same seeds, in-process (no bus):

* ``base``: base weights, no style (the paper's DATS);
* ``aggressive`` / ``conservative``: the most aggressive / most conservative update the levels
  allow, forced for whole episodes (:data:`FORCED`), through the same reset-then-adjust gate as
  the planner's (``weights.apply``);
* a backend URL (``mock://``, ``oracle://``, ``ollama://…``): the style stream on, every 5 s of
  sim time, as ``comdrive eval --style URL`` runs it; ``URL#TEXT`` with the passenger's preference
  TEXT (``oracle://#relaxed``, ``oracle://#in a hurry``).

The report gives per regime: success, collisions, mean speed, time headway to the leader (mean and
p10), the share of time under 1 s of headway, lane changes per km, the RMS of the executed
longitudinal acceleration and jerk, and the executed comfort rate, each rate and mean with its 95 %
interval; and each regime against base on the same seeds as paired differences
(:func:`against_base`), which is what tells a style's effect from the seeds' spread.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

from services.common import weights
from services.common.contract.scene import SceneState
from services.eval.report import interval_rows, intervals, paired
from services.eval.stats import Interval
from services.style.judges import EXTREME_ANSWERS

#: The two extreme updates (``judges.EXTREME_ANSWERS``, the answers of ``mock://?style=``) as
#: adjustments: the top of level I / II on the weights that push a style, the bottom of level III on
#: those that hold it back.
FORCED: dict[str, tuple[tuple[weights.Adjustment, ...], str]] = {
    style: (tuple(weights.Adjustment(**a) for a in answer["adjustments"]), answer["style"])
    for style, answer in EXTREME_ANSWERS.items()
}
REGIME_NAMES = ("base", *FORCED)


class ForcedStyle:
    """A closed-loop StyleHook holding one update (reset-then-adjust on the base weights) and its
    style for the whole episode."""

    def __init__(self, regime: str) -> None:
        if regime not in FORCED:
            raise ValueError(f"unknown forced regime {regime!r}; valid: {', '.join(FORCED)}")
        adjustments, self.style = FORCED[regime]
        self.weights = weights.apply(weights.BASE_WEIGHTS, adjustments)

    def __call__(self, scene: SceneState, sim) -> tuple[dict[str, float], str | None]:
        return dict(self.weights), self.style


def hook_factory(regime: str, **stream_options) -> Callable | None:
    """A picklable StyleHook factory for ``regime``: None for base, a forced update, or the style
    stream with the backend URL ``regime`` (``stream_options``: ``switch_after``, ``min_dwell_s`` of
    its :class:`~services.style.stream.StyleStream`, checked here)."""
    if regime == "base":
        return None
    if regime in FORCED:
        return functools.partial(ForcedStyle, regime)
    if "://" in regime:
        from services.common.contract.style import check_preference_text
        from services.eval.style_hook import InProcessStyle
        from services.style.backends import make_backend
        from services.style.stream import check_steadiness

        url, _, preference = regime.partition("#")
        make_backend(url).close()  # a bad URL fails here, with its reason
        if preference:
            check_preference_text(preference)
        check_steadiness(**stream_options)  # bad options fail here, with their reason
        return functools.partial(InProcessStyle, url, preference=preference or None, **stream_options)
    raise ValueError(f"unknown regime {regime!r}; valid: {', '.join(REGIME_NAMES)} or a backend URL (mock://)")


COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("success", "success_rate", "{:.2f}"),
    ("collisions", "collisions", "{}"),
    ("speed m/s", "mean_speed_mps", "{:.2f}"),
    ("THW mean s", "time_headway_s_mean", "{:.2f}"),
    ("THW p10 s", "time_headway_s_p10", "{:.2f}"),
    ("<1 s share", "headway_under_1s_share", "{:.3f}"),
    ("lane ch./km", "lane_changes_per_km", "{:.2f}"),
    ("RMS acc", "rms_accel_mps2", "{:.2f}"),
    ("RMS jerk", "rms_jerk_mps3", "{:.2f}"),
    ("comfort exec", "comfort_rate_executed", "{:.3f}"),
)


#: The figures a regime is compared with base by, on the same seeds (``report.paired``).
PAIRED_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("collision_rate", "Δ coll", "+.2f"), ("mean_speed_mps", "Δ speed m/s", "+.2f"),
    ("time_headway_s_mean", "Δ THW mean s", "+.2f"), ("comfort_rate_executed", "Δ comfort exec", "+.3f"),
    ("rms_accel_mps2", "Δ RMS acc", "+.2f"), ("rms_jerk_mps3", "Δ RMS jerk", "+.2f"),
)


def row(planner: str, scenario: str, regime: str, report: dict) -> dict:
    """One line of the authority table from an ``evaluate`` report, with the 95 % intervals of
    its figures (``intervals``, from ``per_episode``)."""
    out = {"planner": planner, "scenario": scenario, "regime": regime,
           "episodes": report["episodes"],
           "collisions": sum(bool(e["collision"]) for e in report["per_episode"])}
    for _, key, _ in COLUMNS:
        if key not in out:
            out[key] = report.get(key, math.nan)
    every = intervals(report["per_episode"])
    out["intervals"] = {key: every[key] for _, key, _ in COLUMNS if key in every}
    return out


def regime(report: dict) -> str:
    """The style regime an ``evaluate`` report ran under: its ``regime``, the style backend of a
    `comdrive eval --style` run, else base."""
    return report.get("regime") or report.get("style_backend") or "base"


def against_base(reports: list[dict], bases: list[dict] = ()) -> list[dict]:
    """Each regime's report against the base report of its planner and scenario: the paired
    differences regime − base over the seeds both ran (``report.paired``). ``bases``: more
    reports to find base in, from a run on the same commit (a results file of base weights).
    Where no base ran, the first regime listed is the baseline (``baseline`` names it)."""
    base = {(r["planner"], r["scenario"]): r for r in [*bases, *reports] if regime(r) == "base"}
    for r in reports:  # no base ran: each regime against the first one listed (e.g. two preferences)
        base.setdefault((r["planner"], r["scenario"]), r)
    out = []
    for report in reports:
        b = base.get((report["planner"], report["scenario"]))
        if b is not None and b is not report and regime(report) != "base":
            out.append({"planner": report["planner"], "scenario": report["scenario"], "regime": regime(report),
                        "baseline": regime(b), **paired(b, report, PAIRED_COLUMNS)})
    return out


def format_paired(items: list[dict]) -> str:
    """The regime − base table (markdown), each difference with its 95 % bootstrap interval."""
    from services.common.table import table

    columns = [("planner", "planner", "s"), ("scenario", "scenario", "s"), ("regime", "regime", "s"),
               ("baseline", "vs", "s"), ("seeds", "seeds", "d"), *PAIRED_COLUMNS]
    return table(*interval_rows(items, columns), markdown=True)


def format_table(rows: list[dict]) -> str:
    """The authority table (markdown); a row's figures with ``intervals`` as ``value [lo, hi]``."""
    head = ["planner", "scenario", "regime", *(c[0] for c in COLUMNS)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["planner"], r["scenario"], r["regime"]]
        for _, key, fmt in COLUMNS:
            value = r[key]
            interval = r.get("intervals", {}).get(key)
            if key == "collisions":
                cells.append(f"{value}/{r['episodes']}")
            elif interval is not None:
                text = Interval.from_dict(interval).text(fmt[2:-1])  # "{:.2f}" -> ".2f"
                cells.append("—" if text == "-" else text)
            elif isinstance(value, float) and not math.isfinite(value):
                cells.append("—")
            else:
                cells.append(fmt.format(value))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


#: The figures of each part of a road with parts (``contexts.CONTEXT_FIGURES``) in the context table.
CONTEXT_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("mean_speed_mps", "speed m/s", ".2f"), ("time_headway_s_mean", "THW mean s", ".2f"),
    ("headway_under_1s_share", "<1 s share", ".3f"), ("rms_jerk_mps3", "RMS jerk", ".2f"),
    ("hard_braking_per_km", "hard brakes/km", ".2f"),
)


def context_rows(reports: list[dict]) -> list[dict]:
    """Per report of a road with parts and per part (context label): the figures of
    :data:`CONTEXT_COLUMNS` with their intervals, and against base on the same seeds (``vs_base``,
    paired differences) for the regimes other than base."""
    base = {(r["planner"], r["scenario"]): r for r in reports if regime(r) == "base"}
    out = []
    for report in reports:
        b = base.get((report["planner"], report["scenario"]))
        for label, figures in report.get("per_context", {}).items():
            dotted = {key: f"per_context.{label}.{key}" for key, _, _ in CONTEXT_COLUMNS}
            every = report.get("intervals", {})
            item = {"planner": report["planner"], "scenario": report["scenario"], "regime": regime(report),
                    "context": label, "episodes": figures["episodes"], "share": figures["share"],
                    **{key: figures[key] for key in dotted},
                    "intervals": {key: every[d] for key, d in dotted.items() if d in every}}
            if b is not None and b is not report:
                diff = paired(b, report, [(d, "", "") for d in dotted.values()])
                item["vs_base"] = {"seeds": diff["seeds"], **{key: diff[d] for key, d in dotted.items() if d in diff}}
            out.append(item)
    return out


def format_contexts(items: list[dict]) -> str:
    """The per-part table (markdown): each figure ``value [lo, hi]``, then each regime − base."""
    from services.common.table import table

    head = [("planner", "planner", "s"), ("scenario", "scenario", "s"), ("regime", "regime", "s"),
            ("context", "part", "s"), ("share", "share", ".2f")]
    text = table(*interval_rows(items, [*head, *CONTEXT_COLUMNS]), markdown=True)
    diffs = [{**{k: i[k] for k in ("planner", "scenario", "regime", "context")}, **i["vs_base"]}
             for i in items if "vs_base" in i]
    if diffs:
        columns = [*head[:4], ("seeds", "seeds", "d"),
                   *((key, f"Δ {name}", "+" + fmt) for key, name, fmt in CONTEXT_COLUMNS)]
        text += "\n\nEach regime − base per part, on the same seeds:\n" + table(*interval_rows(diffs, columns),
                                                                                markdown=True)
    return text


def ratios(rows: list[dict]) -> list[dict]:
    """Per planner and scenario with both forced regimes (and base): aggressive / conservative
    mean speed, conservative − aggressive mean headway, conservative − base executed comfort."""
    out = []
    by = {(r["planner"], r["scenario"], r["regime"]): r for r in rows}
    for planner, scenario in dict.fromkeys((r["planner"], r["scenario"]) for r in rows):
        agg, con, base = (by.get((planner, scenario, k)) for k in ("aggressive", "conservative", "base"))
        if agg is None or con is None:
            continue
        item = {"planner": planner, "scenario": scenario,
                "speed_ratio_aggressive_over_conservative": agg["mean_speed_mps"] / con["mean_speed_mps"],
                "headway_gain_conservative_s": con["time_headway_s_mean"] - agg["time_headway_s_mean"]}
        if base is not None:
            item["comfort_conservative_minus_base"] = con["comfort_rate_executed"] - base["comfort_rate_executed"]
        out.append(item)
    return out
