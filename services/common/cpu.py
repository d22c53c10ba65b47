"""The CPU budget of one service process: which cores it may run on and at what niceness.

On the 2-core machine the stack is made for, the planner's control path and the sim come first
and the viz and the style advisor last (``deploy/stack.toml`` gives each service its share;
docs/design/bus.md, "Clock: lockstep and real time", says what each gets). Cores are named relative to the machine so one
stack file fits any core count:

* ``all`` — every core (the default: nothing changes);
* ``last`` — the last core only (the planner's: its worker thread keeps one core busy);
* ``others`` — every core but the last (the viz, the style service: their image work stays off
  the planner's core); on a one-core machine, that core;
* a comma-separated list of core numbers, e.g. ``0,2``.

Torch threads are set by each torch user itself (the planner's ``--threads``, one by default).
"""

from __future__ import annotations

import argparse
import logging
import os

log = logging.getLogger(__name__)

CHOICES_HELP = "all | last | others | a list like 0,1"


def resolve_cpus(spec: str, cpus: list[int] | None = None) -> set[int]:
    """The core numbers ``spec`` names among ``cpus`` (default: the ones this process may use)."""
    available = sorted(cpus if cpus is not None else os.sched_getaffinity(0))
    if not available:
        raise ValueError("no CPU available")
    spec = spec.strip().lower()
    if spec == "all":
        return set(available)
    if spec == "last":
        return {available[-1]}
    if spec == "others":
        return set(available[:-1]) or {available[-1]}
    try:
        wanted = {int(part) for part in spec.split(",") if part.strip()}
    except ValueError:
        raise ValueError(f"cpus must be {CHOICES_HELP}, got {spec!r}") from None
    chosen = wanted & set(available)
    if not chosen:
        raise ValueError(f"cpus {spec!r} names none of the available cores {available}")
    return chosen


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("CPU budget")
    group.add_argument("--cpus", default="all", help=f"cores this service may run on: {CHOICES_HELP}")
    group.add_argument("--nice", type=int, default=0, help="niceness increment (0..19; higher yields the CPU)")


def apply(cpus: str = "all", nice: int = 0, service: str = "") -> dict:
    """Pin this process to ``cpus`` and raise its niceness by ``nice``; returns what was set.
    Raises ValueError with one line for a bad spec."""
    if not 0 <= nice <= 19:
        raise ValueError(f"nice must be in 0..19, got {nice}")
    chosen = resolve_cpus(cpus)
    # On Linux both are per thread: set them on every thread there already is (numpy's BLAS
    # starts some at import); threads started later inherit them from the one starting them.
    base = os.getpriority(os.PRIO_PROCESS, 0)
    for tid in _threads():
        try:
            if chosen != os.sched_getaffinity(tid):
                os.sched_setaffinity(tid, chosen)
            if nice:
                os.setpriority(os.PRIO_PROCESS, tid, min(base + nice, 19))
        except (ProcessLookupError, PermissionError):  # a thread gone meanwhile
            continue
    applied = {"cpus": sorted(os.sched_getaffinity(0)), "nice": os.getpriority(os.PRIO_PROCESS, 0)}
    if cpus != "all" or nice:
        log.info("%s CPU budget: cores %s, niceness %d", service or "process", applied["cpus"], applied["nice"])
    return applied


def apply_from_args(args: argparse.Namespace, service: str) -> dict:
    """:func:`apply` from the options of :func:`add_arguments`; a bad value is one line."""
    try:
        return apply(getattr(args, "cpus", "all"), getattr(args, "nice", 0), service)
    except ValueError as exc:
        raise SystemExit(f"comdrive {service}: {exc}") from None
