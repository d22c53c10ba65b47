"""Looking at and signalling only the processes a test started itself.

Never by name or command line across the machine (another run in the same checkout has the
same command lines): a test signals a ``Popen`` it made through its process group while the
leader is unreaped (:func:`services.launch.processes.stop_process_group`), and a launcher's services
through the ``processes.json`` the launcher writes in the test's own run directory, each
process named by pid *and* start time, signalled through a pidfd so that a reused pid is
never hit.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from services.launch.processes import PROCESSES_FILE, process_start_ticks, stop_process_group

#: (pid, start ticks) of one process.
Proc = tuple[int, int]

REPO = Path(__file__).resolve().parents[1]


def spawn(name: str, endpoint: str, *args: str, log_path: Path) -> subprocess.Popen:
    """``comdrive NAME ARGS`` connected to ``endpoint``, in a process group of its own (so that
    only it is ever signalled), stdout and stderr to ``log_path``."""
    return subprocess.Popen(
        [sys.executable, "-m", "services.cli", name, *args, "--zenoh-connect", endpoint],
        cwd=REPO, stdout=open(log_path, "wb"), stderr=subprocess.STDOUT, start_new_session=True,
    )


def stop(proc: subprocess.Popen, grace_s: float = 15.0) -> int:
    """SIGTERM ``proc``'s group, SIGKILL after ``grace_s``, reap; its exit code."""
    return stop_process_group(proc, grace_s)


def kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL ``proc``'s process group, only while ``proc`` is unreaped (its group is ours)."""
    if proc.returncode is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


def started(run_dir: Path) -> dict[str, Proc]:
    """The processes the launcher of ``run_dir`` started (and itself, as ``launcher``)."""
    try:
        data = json.loads((Path(run_dir) / PROCESSES_FILE).read_text())
    except (OSError, ValueError):
        return {}
    return {name: (entry["pid"], entry["start_ticks"]) for name, entry in data.items()
            if entry.get("start_ticks") is not None}


def is_running(process: Proc) -> bool:
    """Whether that very process (same pid, same start) exists and is not a zombie."""
    pid, ticks = process
    if process_start_ticks(pid) != ticks:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def send(process: Proc, signum: int) -> bool:
    """Signal that very process; False if it is gone (a reused pid is never signalled)."""
    pid, ticks = process
    try:
        fd = os.pidfd_open(pid)
    except (ProcessLookupError, OSError):
        return False
    try:
        if process_start_ticks(pid) != ticks:  # the pidfd holds whoever has the pid now
            return False
        signal.pidfd_send_signal(fd, signum)
        return True
    except ProcessLookupError:
        return False
    finally:
        os.close(fd)


def services_left(run_dir: Path) -> list[str]:
    """The services of the launcher of ``run_dir`` that are still running."""
    return [f"{name} (pid {p[0]})" for name, p in started(run_dir).items()
            if name != "launcher" and is_running(p)]


def wait_for_services(proc: subprocess.Popen, run_dir: Path, names: set[str],
                      timeout_s: float = 120) -> dict[str, Proc]:
    """Wait until the launcher ``proc`` has started every service in ``names`` (and the sim's
    log exists); name -> process."""
    deadline = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None:
            raise AssertionError(f"launcher exited early with {proc.returncode}")
        found = {n: p for n, p in started(run_dir).items() if n != "launcher"}
        if names <= set(found) and (Path(run_dir) / "sim.log").exists():
            return found
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {sorted(names)}; "
                                 f"started: {sorted(found)}")
        time.sleep(0.2)


def clean_up(proc: subprocess.Popen | None, run_dir: Path | None = None) -> None:
    """For a ``finally``: stop the launcher ``proc`` (its services stop with it), then SIGKILL
    whatever of its services is left."""
    if proc is not None:
        stop(proc, grace_s=20.0)
    if run_dir is not None:
        for name, process in started(run_dir).items():
            if name != "launcher" and is_running(process):
                send(process, signal.SIGKILL)


def monitor_bus(proc: subprocess.Popen, run_dir: Path, timeout_s: float = 60.0):
    """A read-only session on the authenticated bus of the launcher ``proc``: the run's monitor
    identity (``<run_dir>/bus/monitor.json5``, written before any service starts)."""
    from services.common import bus as busmod

    config = Path(run_dir) / "bus" / "monitor.json5"
    deadline = time.monotonic() + timeout_s
    while not config.is_file():
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"no {config} (launcher exit code {proc.poll()})")
        time.sleep(0.05)
    return busmod.open_session(str(config))
