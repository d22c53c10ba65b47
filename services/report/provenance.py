"""Where a result came from: the command, the commit and the machine, as its JSON records them.

Benchmarks write ``command``, ``commit`` (``git describe``) and ``machine`` (CPU count, platform,
Python, load average at the start); older reports record only some of these, or none. What a JSON
does not record is reported as :data:`NOT_RECORDED`, never guessed.
"""

from __future__ import annotations

from collections.abc import Sequence

NOT_RECORDED = "not recorded"


def _load(data: dict) -> str | None:
    """The load average(s) a result records, as text (start → end where both are there)."""
    machine = data.get("machine") if isinstance(data.get("machine"), dict) else {}
    start = machine.get("load_average_at_start") or data.get("loadavg_start")
    end = data.get("loadavg_end")
    bench = data.get("planner_bench") if isinstance(data.get("planner_bench"), dict) else {}
    if start is None and "loadavg_before" in bench:
        start, end = [bench["loadavg_before"]], [bench.get("loadavg_after")]
    if start is None:
        return None
    first = lambda v: v[0] if isinstance(v, (list, tuple)) else v  # noqa: E731 (1-minute average)
    text = f"load average {first(start):.2f} at the start"
    if end is not None and first(end) is not None:
        text += f", {first(end):.2f} at the end"
    return text


def machine_text(data: dict) -> str:
    """'2 CPUs, Linux-…, Python 3.11.7, load average 1.02 at the start' or 'not recorded'."""
    machine = data.get("machine")
    parts = []
    if isinstance(machine, dict):
        if machine.get("cpu_count"):
            parts.append(f"{machine['cpu_count']} CPUs")
        if machine.get("platform"):
            parts.append(str(machine["platform"]))
        if machine.get("python"):
            parts.append(f"Python {machine['python']}")
    load = _load(data)
    if load:
        parts.append(load)
    elif parts:
        parts.append(f"load {NOT_RECORDED}")
    return ", ".join(parts) if parts else NOT_RECORDED


def row_commits(rows: Sequence[dict]) -> list[str]:
    """The distinct ``measured_at`` commits of a table's rows, in order of first appearance."""
    seen: list[str] = []
    for row in rows:
        value = row.get("measured_at") if isinstance(row, dict) else None
        if value and value not in seen:
            seen.append(str(value))
    return seen


def lines(data: dict, rows: Sequence[dict] = (), reproduce: str | None = None) -> list[str]:
    """Markdown bullet lines: command, commit and machine of one result (and how to re-make it)."""
    command = data.get("command")
    commit = data.get("commit")
    if not commit:
        commits = row_commits(rows)
        commit = ", ".join(commits) + " (per row: `measured_at`)" if commits else None
    out = [
        f"- command: `{command}`" if command else f"- command: {NOT_RECORDED}",
        f"- commit: `{commit}`" if commit and "(" not in commit else f"- commit: {commit or NOT_RECORDED}",
        f"- machine: {machine_text(data)}",
    ]
    if reproduce and not command:
        out.append(f"- to reproduce: `{reproduce}`")
    return out
