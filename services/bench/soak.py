"""`comdrive bench soak [--minutes M] [--realtime]`: does the stack leak over a long run?

Runs `comdrive up` (every service of the stack file, lockstep by default; ``--realtime``:
sim and style on the wall clock) for a wall duration with more episodes than it can finish,
and every ``--sample-s`` seconds reads each service process's resident memory
(``VmRSS`` in ``/proc/PID/status``) and open file descriptors (``/proc/PID/fd``). A
listening session on the launcher's endpoint sums the sim's episode summaries (the
launcher prints none when it is stopped early), so the deadline misses counted include the
episode cut short at the end. The launcher is then stopped with SIGINT, as with Ctrl-C.

Per service the report gives RSS at the first sample (t0), at the first sample after a
warm-up (imports, the first episodes' caches: "start"), at the end, the growth in % and its linear trend in MB/min, and fds at
start and end. Figures from a loaded machine vary; nothing here asserts.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from services.viz.segments import segment_files
from services.common.keyexprs import SIM_EPISODE

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[2]

#: Episode length (sim s); the launcher gets more episodes than the run can finish.
EPISODE_S = 30.0

#: Default warm-up (wall s) before the "start" sample: the launcher's first episode reports
#: import the evaluation code and its memory settles after about three lockstep episodes.
WARMUP_S = 30.0


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


# ------------------------------------------------------------------------ /proc readers
def children_of(pid: int) -> list[int]:
    """Direct children of ``pid`` (from /proc, every thread's list)."""
    out: list[int] = []
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                out += [int(x) for x in f.read().split()]
    except OSError:
        pass
    return sorted(set(out))


def _service_name(pid: int) -> str | None:
    """``planner`` for ``python -m services.cli planner …``; None for anything else."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            argv = [a.decode(errors="replace") for a in f.read().split(b"\0") if a]
    except OSError:
        return None
    if "services.cli" in argv[:-1]:
        return argv[argv.index("services.cli") + 1]
    return None


def rss_kb(pid: int) -> int | None:
    """Resident set size (``VmRSS``, kB) of ``pid``; None once it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def open_fds(pid: int) -> int | None:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None


def sample(launcher_pid: int) -> dict[str, dict[str, int]]:
    """{service: {"pid", "rss_kb", "fds"}} for the launcher ("up") and each service it runs."""
    pids = {"up": launcher_pid}
    for child in children_of(launcher_pid):
        name = _service_name(child)
        if name is not None:
            pids[name] = child
    out = {}
    for name, pid in pids.items():
        rss, fds = rss_kb(pid), open_fds(pid)
        if rss is not None and fds is not None:
            out[name] = {"pid": pid, "rss_kb": rss, "fds": fds}
    return out


# ----------------------------------------------------------------------------- the run
class _EpisodeTally:
    """Sums the sim's episode summaries seen on the bus (thread-safe)."""

    def __init__(self, endpoint: str, vehicle: str, monitor_config: Path | None = None) -> None:
        """``monitor_config``: the run's read-only identity (``<run dir>/bus/monitor.json5``, written
        by `comdrive up` on an authenticated bus); without it, a plain session on ``endpoint``."""
        from services.common import bus as busmod

        self._lock = threading.Lock()
        self.episodes: list[dict] = []
        if monitor_config is not None and monitor_config.is_file():
            self.bus = busmod.open_session(str(monitor_config), vehicle=vehicle)
        else:
            self.bus = busmod.open_session(connect=[endpoint], vehicle=vehicle)
        self.bus.subscribe(SIM_EPISODE, self._on_episode)

    def _on_episode(self, summary) -> None:
        with self._lock:
            self.episodes.append({"seed": summary.seed, "steps": summary.steps, "reason": summary.reason,
                                  "deadline_misses": summary.deadline_misses, "crashed": summary.crashed,
                                  "stale_plans": summary.stale_plans, "control_age_ms": summary.control_age_ms})

    def snapshot(self) -> list[dict]:
        with self._lock:
            return list(self.episodes)

    def close(self) -> None:
        self.bus.close()


def _up_argv(mode: str, duration_s: float, episode_s: float, vehicle: str, endpoint: str, run_dir: Path,
             no_viz: bool, planner: str | None, stack: str | None) -> list[str]:
    """The ``comdrive up`` command line of a soak: enough episodes for the whole run (lockstep runs
    far faster than real time: they must never run out), its bus on ``endpoint``, its files in
    ``run_dir``."""
    episodes = int(duration_s / (episode_s / 50.0)) + 2
    argv = [sys.executable, "-m", "services.cli", "up", "--no-reference", "--mode", mode,
            "--episodes", str(episodes), "--duration", str(episode_s), "--vehicle", vehicle,
            "--zenoh-listen", endpoint, "--run-dir", str(run_dir / "run"),
            "--summary", str(run_dir / "summary.json")]
    if no_viz:
        argv.append("--no-viz")
    if planner:
        argv += ["--planner", planner]
    if stack:
        argv += ["--stack", stack]
    return argv


def _wait_for_sim(proc: subprocess.Popen, up_log: Path, timeout_s: float = 180.0) -> None:
    """Return once the stack's sim runs (it starts last, once every other service is alive);
    RuntimeError naming ``up_log`` if the launcher exits first or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while "sim" not in sample(proc.pid):
        if proc.poll() is not None:
            raise RuntimeError(f"comdrive up exited with {proc.returncode} before the sim started; see {up_log}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"the stack did not start in {timeout_s:g} s; see {up_log}")
        time.sleep(0.2)


def _sample_until(proc: subprocess.Popen, duration_s: float, sample_s: float, samples: list[dict],
                  tally: _EpisodeTally, bar) -> tuple[str | None, float]:
    """Sample the launcher's processes every ``sample_s`` into ``samples`` for ``duration_s`` of
    wall time (and once more at the end); (why it stopped early or None, the wall seconds)."""
    failed: str | None = None
    t0 = time.monotonic()
    next_at = t0
    while (now := time.monotonic()) < t0 + duration_s:
        if proc.poll() is not None:
            failed = f"comdrive up exited with {proc.returncode} after {now - t0:.0f} s"
            break
        if now >= next_at:
            services = sample(proc.pid)
            samples.append({"t_s": round(now - t0, 1), "services": services})
            next_at += sample_s
            if bar is not None:
                done = tally.snapshot()
                bar.set_postfix(episodes=len(done), misses=sum(e["deadline_misses"] for e in done),
                                rss_mb=f"{sum(s['rss_kb'] for s in services.values()) / 1024:.0f}")
        if bar is not None and min(int(now - t0), bar.total) > bar.n:
            bar.update(min(int(now - t0), bar.total) - bar.n)
        time.sleep(min(0.5, max(next_at - time.monotonic(), 0.01)))
    if failed is None:
        samples.append({"t_s": round(time.monotonic() - t0, 1), "services": sample(proc.pid)})
    return failed, time.monotonic() - t0


def _stop(proc: subprocess.Popen) -> None:
    """Stop the launcher as Ctrl-C does (it stops every service); kill it after 60 s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _recording_figures(recording: Path) -> dict:
    """The size (MiB, None without a file) and the number of segments of the run's recording."""
    segments = segment_files(recording)
    return {"recording_mb": round(sum(p.stat().st_size for p in segments) / 2**20, 1) if segments else None,
            "recording_segments": len(segments)}


def run_soak(
    duration_min: float = 10.0,
    realtime: bool = False,
    *,
    sample_s: float = 10.0,
    warmup_s: float | None = None,
    episode_s: float = EPISODE_S,
    no_viz: bool = False,
    stack: str | None = None,
    run_dir: str | Path | None = None,
    vehicle: str = "soak",
    progress: bool = True,
    planner: str | None = None,
) -> dict:
    """Run the stack for ``duration_min`` minutes of wall time and sample it; see the module doc.

    ``warmup_s`` (default :data:`WARMUP_S`, at least ``sample_s``): the "start" figures are
    the first sample taken at least this long after the sim started. Returns the report as a
    dict (with every sample).
    """
    if duration_min <= 0 or sample_s <= 0:
        raise ValueError("duration_min and sample_s must be positive")
    warmup_s = max(WARMUP_S, sample_s) if warmup_s is None else warmup_s
    duration_s = duration_min * 60.0
    mode = "realtime" if realtime else "lockstep"
    endpoint = _free_endpoint()
    run_dir = Path(run_dir) if run_dir else Path(tempfile.mkdtemp(prefix=f"comdrive-soak-{mode}-"))
    argv = _up_argv(mode, duration_s, episode_s, vehicle, endpoint, run_dir, no_viz, planner, stack)
    run_dir.mkdir(parents=True, exist_ok=True)
    out_log = open(run_dir / "up.log", "wb")
    proc = subprocess.Popen(argv, cwd=REPO, stdout=out_log, stderr=subprocess.STDOUT)
    log.info("soak (%s, %.1f min): %s", mode, duration_min, " ".join(argv[3:]))
    tally: _EpisodeTally | None = None
    samples: list[dict] = []
    bar = None
    try:
        _wait_for_sim(proc, run_dir / "up.log")
        tally = _EpisodeTally(endpoint, vehicle, run_dir / "run" / "bus" / "monitor.json5")
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=round(duration_s), desc=f"soak {mode}", unit="s", file=sys.stderr)
        failed, wall_s = _sample_until(proc, duration_s, sample_s, samples, tally, bar)
    finally:
        if bar is not None:
            bar.close()
        _stop(proc)
        time.sleep(0.2)
        done = tally.snapshot() if tally is not None else []
        if tally is not None:
            tally.close()
        out_log.close()
    report = summarise(samples, done, warmup_s=warmup_s)
    report.update(_recording_figures(run_dir / "run" / "recording.rrd"))
    report.update({
        "mode": mode, "minutes": duration_min, "wall_s": round(wall_s, 1), "sample_s": sample_s,
        "warmup_s": warmup_s, "episode_s": episode_s, "run_dir": str(run_dir),
        "launcher_exit": proc.returncode, "failed": failed, "samples": samples,
    })
    return report


def summarise(samples: list[dict], episodes: list[dict], warmup_s: float) -> dict:
    """Per-service start/end/growth figures from the samples, plus the episode totals."""
    names = sorted({n for s in samples for n in s["services"]}, key=lambda n: (n != "up", n))
    per_service: dict[str, dict] = {}
    for name in names:
        series = [(s["t_s"], s["services"][name]) for s in samples if name in s["services"]]
        warm = [x for x in series if x[0] >= warmup_s] or series
        (t_start, start), (t_end, end) = warm[0], warm[-1]
        ts = np.array([t for t, _ in warm])
        rss_mb = np.array([v["rss_kb"] / 1024.0 for _, v in warm])
        slope = float(np.polyfit(ts / 60.0, rss_mb, 1)[0]) if len(warm) >= 3 and np.ptp(ts) > 0 else math.nan
        per_service[name] = {
            "pid": end["pid"],
            "rss_first_mb": round(series[0][1]["rss_kb"] / 1024.0, 1),
            "rss_start_mb": round(start["rss_kb"] / 1024.0, 1),
            "rss_end_mb": round(end["rss_kb"] / 1024.0, 1),
            "rss_max_mb": round(float(rss_mb.max()), 1),
            "rss_growth_pct": round(100.0 * (end["rss_kb"] - start["rss_kb"]) / start["rss_kb"], 1),
            "rss_trend_mb_per_min": round(slope, 2) if not math.isnan(slope) else None,
            "fds_start": start["fds"],
            "fds_end": end["fds"],
            "fds_max": max(v["fds"] for _, v in warm),
            "window_s": [t_start, t_end],
        }
    steps = sum(e["steps"] for e in episodes)
    misses = sum(e["deadline_misses"] for e in episodes)
    return {
        "services": per_service,
        "episodes": len(episodes),
        "episodes_completed": sum(e["reason"] != "stopped" for e in episodes),
        "steps": steps,
        "deadline_misses": misses,
        "deadline_miss_rate": misses / steps if steps else None,
        "crashes": sum(e["crashed"] for e in episodes),
        "stale_plans": sum(e.get("stale_plans", 0) for e in episodes),
        "control_age_ms": _percentiles([a for e in episodes for a in e.get("control_age_ms", [])]),
    }


def _percentiles(values: list[float]) -> dict:
    if not values:
        return {"p50": None, "p99": None}
    return {"p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99))}


def print_report(report: dict) -> None:
    from services.common.table import table

    rows = [{"service": name, **figures} for name, figures in report["services"].items()]
    print(f"soak, {report['mode']}: {report['wall_s']:.0f} s wall, sampled every {report['sample_s']:.0f} s "
          f"(start = first sample after {report['warmup_s']:.0f} s)")
    print(table(rows, [
        ("service", "service", "s"), ("rss_first_mb", "RSS t0 MB", ".1f"),
        ("rss_start_mb", "RSS start MB", ".1f"), ("rss_end_mb", "RSS end MB", ".1f"),
        ("rss_growth_pct", "growth %", ".1f"), ("rss_trend_mb_per_min", "trend MB/min", ".2f"),
        ("fds_start", "fds start", "d"), ("fds_end", "fds end", "d"), ("fds_max", "fds max", "d"),
    ]))
    rate = report["deadline_miss_rate"]
    print(f"episodes {report['episodes']} ({report['episodes_completed']} completed, {report['crashes']} crashed), "
          f"steps {report['steps']}, deadline misses {report['deadline_misses']}"
          + (f" ({1000 * rate:.2f} per 1000 steps)" if rate is not None else ""))
    age = report.get("control_age_ms") or {}
    if age.get("p50") is not None:
        print(f"control age p50 {age['p50']:.1f} ms  p99 {age['p99']:.1f} ms, stale-plan controls "
              f"{report.get('stale_plans', 0)}")
    if report.get("recording_mb") is not None:
        print(f"viz recording: {report['recording_mb']:.1f} MB in {report['recording_segments']} segment(s)")
    if report.get("failed"):
        print(f"FAILED: {report['failed']} (logs: {report['run_dir']})")
