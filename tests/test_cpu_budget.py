"""The CPU budget of a service process (``services.common.cpu``)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from services.common import cpu

REPO = Path(__file__).resolve().parents[1]


def test_core_names_resolve_relative_to_the_machine():
    assert cpu.resolve_cpus("all", [0, 1]) == {0, 1}
    assert cpu.resolve_cpus("last", [0, 1]) == {1}
    assert cpu.resolve_cpus("others", [0, 1, 2, 3]) == {0, 1, 2}
    assert cpu.resolve_cpus("others", [0]) == {0}  # one core: it is everybody's
    assert cpu.resolve_cpus("0,7", [0, 1]) == {0}
    with pytest.raises(ValueError, match="names none"):
        cpu.resolve_cpus("5", [0, 1])
    with pytest.raises(ValueError, match="cpus must be"):
        cpu.resolve_cpus("fast", [0, 1])


@pytest.mark.slow  # a child interpreter
def test_a_budget_applies_to_every_thread_of_the_process():
    code = (
        "import os, threading, time\n"
        "ev = threading.Event(); t = threading.Thread(target=ev.wait, daemon=True); t.start()\n"
        "from services.common import cpu\n"
        "print(cpu.apply('last', 5, 'test'))\n"
        "tids = [int(x) for x in os.listdir('/proc/self/task')]\n"
        "print(sorted({os.getpriority(os.PRIO_PROCESS, x) for x in tids}), "
        "sorted({tuple(sorted(os.sched_getaffinity(x))) for x in tids}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    last = max(os.sched_getaffinity(0))
    base = os.getpriority(os.PRIO_PROCESS, 0)
    lines = out.stdout.strip().splitlines()
    assert lines[-1] == f"[{min(base + 5, 19)}] [({last},)]", out.stdout


@pytest.mark.slow  # a service process
def test_a_bad_budget_is_one_line():
    proc = subprocess.run([sys.executable, "-m", "services.cli", "viz", "--cpus", "99"], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0 and "comdrive viz: cpus '99' names none" in proc.stderr
