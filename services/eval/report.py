"""Closed-loop evaluation reports: the columns of their table and the JSON file.

The table itself is :func:`services.common.table.table` (``table(reports, EVAL_COLUMNS)``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from services.common import jsonio
from services.common.table import Column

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
