"""`comdrive eval --workers N`: the same report as the serial run, but for the latencies."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from services.cli import main
from services.eval.closed_loop import cycle_builder, evaluate, worker_pool
from services.launch.processes import process_start_ticks
from tests.conftest import wait_until
from tests.procs import Proc, is_running, send

REPO = Path(__file__).resolve().parents[1]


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


_ORPHANING_PARENT = """
import os, sys, time
from services.eval.closed_loop import worker_pool
pool = worker_pool(2)
pids = {pool.submit(os.getpid).result() for _ in range(6)}
for _ in range(4):
    pool.submit(time.sleep, 120)  # episodes queued to the workers
print(" ".join(map(str, sorted(pids))), flush=True)
time.sleep(120)
"""


def test_pool_workers_end_when_their_parent_is_killed():
    """``kill -9`` of a run (or the OOM killer) must not leave its workers running queued episodes."""
    proc = subprocess.Popen([sys.executable, "-c", _ORPHANING_PARENT], stdout=subprocess.PIPE,
                            text=True, cwd=REPO)
    workers: list[Proc] = []  # each by pid and start time: a reused pid is never looked at or signalled
    try:
        workers = [(pid, process_start_ticks(pid)) for pid in map(int, proc.stdout.readline().split())]
        assert workers and all(is_running(w) for w in workers)
        proc.kill()  # the parent alone (our own unreaped child): its workers must notice by themselves
        proc.wait(10)
        wait_until(lambda: not any(is_running(w) for w in workers), timeout_s=10.0,
                   what="the workers of a killed parent to exit")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        proc.stdout.close()
        for worker in workers:  # the workers this test started, should they have outlived it
            send(worker, signal.SIGKILL)


def test_a_worker_whose_parent_died_before_it_started_exits_at_once():
    """A worker that starts after its pool's parent died has init for its parent already: told the
    pid it was started by, it exits at once instead of waiting for a change that never comes."""
    code = ("import sys, time; from services.common.workers import exit_with_parent; "
            "exit_with_parent(int(sys.argv[1])); time.sleep(60); sys.exit(0)")
    # the pid it was started by, no longer its parent (a pid that is not this test's)
    done = subprocess.run([sys.executable, "-c", code, str(os.getpid() + 1)], cwd=REPO, timeout=30)
    assert done.returncode == 1
    # its parent alive: the worker goes on (and ends here on its own)
    code_alive = ("import os, sys; from services.common.workers import exit_with_parent; "
                  "exit_with_parent(os.getppid()); sys.exit(0)")
    assert subprocess.run([sys.executable, "-c", code_alive], cwd=REPO, timeout=30).returncode == 0
