"""The launcher's child processes: start one (:class:`Child`, its own process group, its log
file), see whether it exited without reaping it, stop its whole group (SIGTERM, then SIGKILL),
and the run directory's record of every process started (:data:`PROCESSES_FILE`)."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import time
from pathlib import Path

from services.common import bus as busmod
from services.common import jsonio

log = logging.getLogger(__name__)

GRACE_S = 5.0


def process_start_ticks(pid: int) -> int | None:
    """When ``pid`` started (clock ticks since boot, ``/proc/PID/stat`` field 22), or None if
    there is no such process: with the pid it names one process, even after pid reuse."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[19])
    except (OSError, IndexError, ValueError):
        return None


#: The file in a run directory naming every process the launcher started: ``{name: {"pid",
#: "start_ticks"}}`` (see :func:`process_start_ticks`). Tests use it to look at, and signal,
#: exactly the processes of their own run.
PROCESSES_FILE = "processes.json"


def exit_status(proc: subprocess.Popen) -> int | None:
    """``proc``'s exit code (negative: killed by that signal) once it has exited, else None,
    *without reaping it*: while it is an unreaped zombie its pid — the id of its process group
    — cannot be given to another process, so signalling that group is safe."""
    if proc.returncode is not None:
        return proc.returncode
    try:
        info = os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
    except ChildProcessError:  # reaped elsewhere
        return proc.poll()
    if info is None:
        return None
    return info.si_status if info.si_code == os.CLD_EXITED else -info.si_status


def stop_process_group(proc: subprocess.Popen, grace_s: float = GRACE_S, name: str = "") -> int:
    """Stop ``proc`` and its process group (``start_new_session=True``): SIGTERM, SIGKILL after
    ``grace_s``, then reap it. The group is signalled only before ``proc`` is reaped (see
    :func:`exit_status`); a ``proc`` already reaped is left alone. Returns its exit code."""

    def signal_group(signum: int) -> None:
        if proc.returncode is None:  # not reaped: the group id is still ours
            try:
                os.killpg(proc.pid, signum)
            except (ProcessLookupError, PermissionError):
                pass

    if exit_status(proc) is None:
        signal_group(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        while exit_status(proc) is None and time.monotonic() < deadline:
            time.sleep(0.02)
        if exit_status(proc) is None:
            log.warning("%s did not stop in %.0f s: killing", name or proc.pid, grace_s)
    signal_group(signal.SIGKILL)  # the leader, if still there, and whatever it left in its group
    if exit_status(proc) is None:  # not a group leader after all (started without a session)
        proc.kill()
    return proc.wait()


class Child:
    """One service process; output goes to ``<run_dir>/<name>.log``."""

    def __init__(self, name: str, argv: list[str], log_path: Path, required: bool,
                 env: dict[str, str] | None = None, grace_s: float = GRACE_S) -> None:
        self.name = name
        self.grace_s = grace_s  # SIGTERM, then SIGKILL after this long
        self.argv = argv
        self.required = required
        self.log_path = log_path
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen(
            argv,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # own process group: signals reach its children too
            # the child stops by itself if this launcher dies without stopping it (SIGKILL)
            env={**os.environ, **(env or {}), busmod.ENV_PARENT_PID: str(os.getpid())},
        )
        self.start_ticks = process_start_ticks(self.proc.pid)
        self.reported = False

    def poll(self) -> int | None:
        """Exit code once exited (the process is not reaped until :meth:`stop`)."""
        return exit_status(self.proc)

    def tail(self, lines: int = 5) -> str:
        try:
            text = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return " | ".join(text[-lines:])

    def stop(self) -> None:
        stop_process_group(self.proc, self.grace_s, self.name)
        self._log.close()



def write_processes(run_dir: Path, children: list[Child]) -> None:
    """Record the launcher and ``children`` (pid and start time) in ``run_dir/PROCESSES_FILE``."""
    jsonio.write_atomic(run_dir / PROCESSES_FILE, {
        "launcher": {"pid": os.getpid(), "start_ticks": process_start_ticks(os.getpid())},
        **{c.name: {"pid": c.proc.pid, "start_ticks": c.start_ticks} for c in children},
    })
