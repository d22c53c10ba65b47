"""A passenger's preference on a running stack: `comdrive up --preference` puts it into the style
prompt, `comdrive prefer` changes it with the run's passenger identity, and no other identity may."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.common.contract.style import Preference, StyleDecision
from services.common.keyexprs import PASSENGER_PREFERENCE, STYLE_DECISION
from tests.conftest import free_port, wait_until
from tests.procs import clean_up, monitor_bus
from tests.test_trust import STACK as TRUST_STACK

REPO = Path(__file__).resolve().parents[1]
STACK = TRUST_STACK.replace('"mock://?hang=1"', '"mock://"')  # a style that answers
assert STACK != TRUST_STACK


def _told(decision: StyleDecision) -> str | None:
    marker = "- the passenger's preference: \""
    if marker not in decision.question:
        return None
    return decision.question.split(marker, 1)[1].split('"', 1)[0]


@pytest.mark.slow  # a `comdrive up` run (processes, TLS) and `comdrive prefer` against it
def test_the_preference_reaches_the_prompt_and_only_the_passenger_may_change_it(tmp_path: Path) -> None:
    stack, run_dir = tmp_path / "stack.toml", tmp_path / "run"
    stack.write_text(STACK)
    argv = [sys.executable, "-m", "services.cli", "up", "--stack", str(stack), "--scenario", "highway-4-2.0",
            "--duration", "3600", "--no-viz", "--no-reference", "--mode", "realtime",
            "--preference", "relaxed", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(run_dir)]
    proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    monitor = None
    try:
        monitor = monitor_bus(proc, run_dir)
        told: list[str | None] = []
        monitor.subscribe(STYLE_DECISION, lambda d: told.append(_told(d)))
        assert wait_until(lambda: told or proc.poll() is not None, 90), "no style decision"
        assert told[0] == "relaxed"
        # the monitor identity may not set a preference: denied by the run's access rules
        monitor.publisher(PASSENGER_PREFERENCE).put(Preference(seq=time.time_ns(), text="in a hurry"))
        n = len(told)
        assert wait_until(lambda: len(told) > n or proc.poll() is not None, 30)
        assert told[-1] == "relaxed"
        done = subprocess.run([sys.executable, "-m", "services.cli", "prefer", "in a hurry", "--run-dir", str(run_dir)],
                              cwd=REPO, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr[-2000:]
        assert "in force: 'in a hurry'" in done.stdout
        n = len(told)
        assert wait_until(lambda: len(told) > n or proc.poll() is not None, 30)
        assert told[-1] == "in a hurry"
        bad = subprocess.run([sys.executable, "-m", "services.cli", "prefer", "x" * 300, "--run-dir", str(run_dir)],
                             cwd=REPO, capture_output=True, text=True, timeout=60)
        assert bad.returncode != 0 and "at most 200 characters" in bad.stderr
    finally:
        if monitor is not None:
            monitor.close()
        clean_up(proc, run_dir)


def test_up_refuses_a_bad_preference_before_starting_anything(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "services.cli", "up", "--preference", "calm\x07",
                           "--run-dir", str(tmp_path / "run")], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode != 0 and "control characters" in done.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("flag, value, why", [("--min-dwell-s", "-1", "min_dwell_s must be a finite number"),
                                              ("--switch-after", "0", "switch_after must be a whole number")])
def test_up_refuses_bad_steadiness_options_before_starting_anything(tmp_path: Path, flag: str, value: str,
                                                                    why: str) -> None:
    done = subprocess.run([sys.executable, "-m", "services.cli", "up", flag, value, "--run-dir", str(tmp_path / "run")],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode != 0 and why in done.stderr
    assert not (tmp_path / "run").exists()


def test_up_hands_its_style_options_to_the_style_service_in_place_of_the_stack_files():
    from services.launch.up import UpOptions, _service_args

    options = UpOptions(switch_after=3, min_dwell_s=0.0, preference="relaxed")
    argv = _service_args("style", ["--backend", "mock://", "--min-dwell-s", "20"], options, None)
    assert argv[argv.index("--min-dwell-s") + 1] == "0.0" and argv.count("--min-dwell-s") == 1
    assert argv[argv.index("--switch-after") + 1] == "3" and argv[argv.index("--preference") + 1] == "relaxed"
    assert "--min-dwell-s" not in _service_args("planner", [], options, None)
