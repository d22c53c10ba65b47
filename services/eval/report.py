"""Result tables for the terminal and the README (plain text, no dependencies)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from services.common import jsonio

EVAL_COLUMNS: tuple[tuple[str, str, str], ...] = (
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
    ("back_off_rate", "back-off", ".3f"),
    ("planner_latency_ms.p50", "lat p50 ms", ".2f"),
    ("planner_latency_ms.p99", "lat p99 ms", ".2f"),
)


def _get(row: dict, dotted: str):
    value = row
    for part in dotted.split("."):
        if not isinstance(value, dict) or part not in value:
            return None
        value = value[part]
    return value


def _fmt(value, fmt: str) -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and math.isnan(value):
        return "-"
    if fmt == "s":
        return str(value)
    return format(value, fmt)


def table(
    rows: Sequence[dict], columns: Sequence[tuple[str, str, str]] = EVAL_COLUMNS, markdown: bool = False
) -> str:
    """Render rows as an aligned text table (or a Markdown table)."""
    header = [title for _, title, _ in columns]
    body = [[_fmt(_get(row, key), fmt) for key, _, fmt in columns] for row in rows]
    if markdown:
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in body]
        return "\n".join(lines)
    widths = [max(len(h), *(len(r[i]) for r in body)) if body else len(h) for i, h in enumerate(header)]
    fmt_row = lambda cells: "  ".join(c.rjust(w) for c, w in zip(cells, widths))  # noqa: E731
    lines = [fmt_row(header), fmt_row(["-" * w for w in widths])]
    lines += [fmt_row(r) for r in body]
    return "\n".join(lines)


def write_reports(reports: Sequence[dict], path: str | Path) -> Path:
    """Write one report as itself, several as ``{"runs": [...]}``; returns the path."""
    # strict JSON (a missing figure is null, never a bare NaN), written atomically
    return jsonio.write_atomic(path, reports[0] if len(reports) == 1 else {"runs": list(reports)})
