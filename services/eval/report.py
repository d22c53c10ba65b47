"""Closed-loop evaluation reports: the columns of their table, their intervals and the JSON file.

The table itself is :func:`services.common.table.table` (``table(reports, EVAL_COLUMNS)``);
:func:`interval_rows` writes each figure that has an interval as ``0.90 [0.60, 0.98]``. The
intervals are computed from ``per_episode`` (:func:`intervals`, :func:`paired`), so a report
written before they existed gets them too. Which interval for which figure:
docs/design/evaluation.md, "Intervals".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from services.common import jsonio
from services.common.table import Column, lookup
from services.eval import stats
from services.eval.contexts import CONTEXT_FIGURES

EVAL_COLUMNS: tuple[Column, ...] = (
    ("scenario", "scenario", "s"),
    ("planner", "planner", "s"),
    ("episodes", "n", "d"),
    ("success_rate", "success", ".2f"),
    ("collision_rate", "coll", ".2f"),
    ("offroad_rate", "offroad", ".2f"),
    ("mean_speed_mps", "speed m/s", ".1f"),
    ("progress_m", "progress m", ".0f"),
    ("comfort_rate_executed", "comfort exec", ".3f"),
    ("comfort_rate_plans", "comfort plans", ".3f"),
    ("comfort_metric", "comfort metric", ".2f"),
    ("temporal_consistency_m", "consistency m", ".3f"),
    ("fallback_rate", "fallback", ".3f"),
    ("escape_rate", "escape", ".3f"),
    ("start_rate", "start", ".3f"),
    ("back_off_rate", "back-off", ".3f"),
    ("slower_rate", "slower", ".3f"),
    ("planner_latency_ms.p50", "lat p50 ms", ".2f"),
    ("planner_latency_ms.p99", "lat p99 ms", ".2f"),
)


def write_reports(reports: Sequence[dict], path: str | Path, meta: dict | None = None) -> Path:
    """Write one report as itself, several as ``{"runs": [...]}``, with ``meta`` (where the result
    comes from: ``provenance.record()``) at the top; returns the path."""
    data = dict(reports[0]) if len(reports) == 1 else {"runs": list(reports)}
    data.update(meta or {})
    # strict JSON (a missing figure is null, never a bare NaN), written atomically
    return jsonio.write_atomic(path, data)


#: Each rate of the report and the per-episode flag it counts: Wilson intervals.
RATE_FLAGS = {"success_rate": "success", "collision_rate": "collision", "offroad_rate": "offroad"}
#: The figures the report averages over episodes that get a bootstrap interval over seeds.
MEAN_FIGURES = ("mean_speed_mps", "progress_m", "comfort_rate_executed", "rms_jerk_mps3", "rms_accel_mps2",
                "time_headway_s_mean", "fallback_rate", "escape_rate", "start_rate", "back_off_rate", "slower_rate")
#: The figures two runs on the same seeds are compared by (:func:`paired`), with their columns.
PAIRED_COLUMNS: tuple[Column, ...] = (
    ("success_rate", "Δ success", "+.2f"),
    ("collision_rate", "Δ coll", "+.2f"),
    ("offroad_rate", "Δ offroad", "+.2f"),
    ("mean_speed_mps", "Δ speed m/s", "+.2f"),
    ("progress_m", "Δ progress m", "+.0f"),
    ("comfort_rate_executed", "Δ comfort exec", "+.3f"),
    ("time_headway_s_mean", "Δ THW mean s", "+.2f"),
    ("rms_accel_mps2", "Δ RMS acc", "+.2f"),
    ("rms_jerk_mps3", "Δ RMS jerk", "+.2f"),
)
COMPARISON_COLUMNS: tuple[Column, ...] = (
    ("scenario", "scenario", "s"), ("planner", "planner", "s"), ("baseline", "vs", "s"), ("seeds", "seeds", "d"),
    *PAIRED_COLUMNS,
)


def _value(episode: dict, figure: str):
    """One episode's value of a report figure: the flag behind a rate, else the figure itself; a
    dotted name reaches into the episode (``per_context.dense.mean_speed_mps``)."""
    if figure in RATE_FLAGS:
        return episode.get(RATE_FLAGS[figure])
    return lookup(episode, figure)


def context_keys(episodes: Sequence[dict]) -> list[str]:
    """The dotted names of the per-context figures the episodes record
    (``per_context.<label>.<figure>``, :data:`services.eval.contexts.CONTEXT_FIGURES`)."""
    labels = dict.fromkeys(label for e in episodes for label in e.get("per_context", {}))
    return [f"per_context.{label}.{figure}" for label in labels for figure in CONTEXT_FIGURES]


def intervals(episodes: Sequence[dict]) -> dict[str, dict]:
    """{figure: interval (``stats.Interval.as_dict``)} of each rate (Wilson) and each mean
    (bootstrap over seeds) of :data:`MEAN_FIGURES` that the episodes record."""
    out = {}
    for figure, flag in RATE_FLAGS.items():
        if any(flag in e for e in episodes):
            out[figure] = stats.rate([e.get(flag) for e in episodes]).as_dict()
    for figure in MEAN_FIGURES:
        if any(figure in e for e in episodes):
            out[figure] = stats.bootstrap_mean([e.get(figure) for e in episodes]).as_dict()
    for figure in context_keys(episodes):
        out[figure] = stats.bootstrap_mean([_value(e, figure) for e in episodes]).as_dict()
    return out


def paired(base: dict, other: dict, columns: Sequence[Column] = PAIRED_COLUMNS) -> dict:
    """``other`` − ``base`` on the seeds both ran (matched by ``per_episode[*].seed``):
    ``{"seeds": n, figure: interval, ...}`` for each figure of ``columns`` both record."""
    by_seed = {e["seed"]: e for e in base["per_episode"]}
    pairs = [(by_seed[e["seed"]], e) for e in other["per_episode"] if e["seed"] in by_seed]
    out: dict = {"seeds": len(pairs)}
    for figure, _, _ in columns:
        a, b = [_value(x, figure) for x, _ in pairs], [_value(y, figure) for _, y in pairs]
        if any(v is not None for v in a) and any(v is not None for v in b):
            out[figure] = stats.paired_difference(a, b).as_dict()
    return out


def comparisons(reports: Sequence[dict]) -> list[dict]:
    """Per scenario that two or more planners ran: each planner against the first one listed,
    as :func:`paired` differences, labelled ``scenario``, ``planner`` and ``baseline``."""
    first: dict[str, dict] = {}
    out = []
    for report in reports:
        base = first.setdefault(report["scenario"], report)
        if base is not report:
            out.append({"scenario": report["scenario"], "planner": report["planner"],
                        "baseline": base["planner"], **paired(base, report)})
    return out


def _plain(value, fmt: str) -> str | None:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    return str(value) if fmt == "s" else format(value, fmt)


def interval_rows(rows: Sequence[dict], columns: Sequence[Column]) -> tuple[list[dict], list[Column]]:
    """The rows and columns for :func:`~services.common.table.table` with each figure that has an
    interval in a row's ``intervals`` written ``value [lo, hi]`` in that column's format. A cell
    that is itself an interval dict (a :func:`paired` figure) is written the same way."""
    def interval_of(row: dict, key: str) -> dict | None:
        cell = row.get(key)
        return cell if isinstance(cell, dict) and "lo" in cell else row.get("intervals", {}).get(key)

    keys = {key for key, _, _ in columns if any(interval_of(r, key) for r in rows)}
    out = []
    for row in rows:
        shown = dict(row)
        for key, _, fmt in columns:
            if key in keys:
                iv = interval_of(row, key)
                text = stats.Interval.from_dict(iv).text(fmt) if iv else _plain(row.get(key), fmt)
                shown[key] = None if text == "-" else text
        out.append(shown)
    return out, [(key, title, "s" if key in keys else fmt) for key, title, fmt in columns]
