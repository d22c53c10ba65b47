"""`comdrive eval --workers N`: the same report as the serial run, but for the latencies."""

import json

import pytest

from services.cli import main
from services.eval.closed_loop import cycle_builder, evaluate, worker_pool


def _without_latencies(report: dict) -> str:
    """The report as JSON text (NaN compares equal that way) without the latency figures."""
    def strip(d: dict) -> dict:
        return {k: v for k, v in d.items() if k != "planner_latency_ms"}

    report = strip(report)
    report["per_episode"] = [strip(e) for e in report["per_episode"]]
    return json.dumps(report, sort_keys=True)


@pytest.mark.slow
def test_workers_give_the_serial_report_for_fts_and_diffusion():
    seeds = [1000, 1001, 1002]
    build = cycle_builder("diffusion")  # the cycle is reused across seeds serially, fresh per worker
    serial = {p: evaluate("merge", p, seeds, cycle_factory=build if p == "diffusion" else None)
              for p in ("fts", "diffusion")}
    done: list[int] = []
    with worker_pool(2) as pool:
        parallel = {p: evaluate("merge", p, seeds, cycle_factory=build if p == "diffusion" else None,
                                pool=pool, progress=lambda seed, _s: done.append(seed))
                    for p in ("fts", "diffusion")}
    assert sorted(done) == sorted(seeds * 2)
    for planner in ("fts", "diffusion"):
        assert [e["seed"] for e in parallel[planner]["per_episode"]] == seeds
        assert _without_latencies(parallel[planner]) == _without_latencies(serial[planner])
        assert len(parallel[planner]["planner_latency_ms"]) == 2  # measured in the workers, still there


def test_workers_must_be_positive():
    with pytest.raises(SystemExit, match="--workers must be >= 1"):
        main(["eval", "--planner", "fts", "--seeds", "1", "--workers", "0"])
    with pytest.raises(ValueError, match="workers"):
        worker_pool(0)
