"""Plain-text (or Markdown) result tables for the terminal: no dependencies.

A column is ``(key, title, format)``: ``key`` may be dotted (``"latency_ms.p50"`` reads
``row["latency_ms"]["p50"]``), ``format`` is a :func:`format` spec or ``"s"`` for ``str``;
a missing value or a NaN prints as ``-``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

Column = tuple[str, str, str]  # (dotted key, title, format spec)


def lookup(row: dict, dotted: str):
    """``row``'s value under a dotted key (``planner_latency_ms.p50``), None where a part is missing."""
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


def table(rows: Sequence[dict], columns: Sequence[Column], markdown: bool = False) -> str:
    """Render rows as an aligned text table (or a Markdown table)."""
    header = [title for _, title, _ in columns]
    body = [[_fmt(lookup(row, key), fmt) for key, _, fmt in columns] for row in rows]
    if markdown:
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in body]
        return "\n".join(lines)
    widths = [max(len(h), *(len(r[i]) for r in body)) if body else len(h) for i, h in enumerate(header)]
    fmt_row = lambda cells: "  ".join(c.rjust(w) for c, w in zip(cells, widths))  # noqa: E731
    lines = [fmt_row(header), fmt_row(["-" * w for w in widths])]
    lines += [fmt_row(r) for r in body]
    return "\n".join(lines)
