"""Fault injection on real service processes over loopback zenoh (issue "Reliability", item 1).

Every test starts the real services (``python -m services.cli …``), injects one fault —
a process killed, a backend slower than its period or hanging, the zenoh listener gone —
prints the figure it measures (``pytest -s`` shows it) and asserts the target.

Each run is a few sim seconds: the machine these run on is small and shared.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from services.common import bus as busmod
from services.common import weights as W
from services.common.contract.scene import Control, EpisodeSummary, SceneState
from services.common.contract.plan import PlanMessage
from services.common.contract.style import StyleDecision, StyleStatus
from services.sim.service import FALLBACK_DECEL_MPS2
from services.common.keyexprs import PLANNER_CONTROL, PLANNER_PLAN, SIM_EPISODE, SIM_SCENE, STYLE_DECISION, STYLE_STATUS
from tests.conftest import free_endpoint, wait_until
from tests.procs import (
    clean_up, is_running, kill_group, monitor_bus, send, services_left, spawn, stop, wait_for_services,
)

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------ helpers
class Tap:
    """The test's own view of the bus: scenes, plans and controls by step (first seen, with
    the wall time it arrived), style decisions and statuses, episode summaries."""

    def __init__(self, bus: busmod.Bus) -> None:
        self.scenes: dict[int, SceneState] = {}
        self.plans: dict[int, PlanMessage] = {}
        self.controls: dict[int, tuple[float, Control]] = {}
        self.decisions: list[StyleDecision] = []
        self.statuses: list[StyleStatus] = []
        self.episodes: list[EpisodeSummary] = []
        self.latest: SceneState | None = None
        bus.subscribe(SIM_SCENE, self._on_scene, maxsize=4096)
        bus.subscribe(PLANNER_PLAN, lambda p: self.plans.setdefault(p.step, p), maxsize=4096)
        bus.subscribe(PLANNER_CONTROL, lambda c: self.controls.setdefault(c.step, (time.monotonic(), c)), maxsize=4096)
        bus.subscribe(STYLE_DECISION, self.decisions.append)
        bus.subscribe(STYLE_STATUS, self.statuses.append, maxsize=1024)
        bus.subscribe(SIM_EPISODE, self.episodes.append)

    def _on_scene(self, scene: SceneState) -> None:
        self.scenes.setdefault(scene.step, scene)
        self.latest = scene

    def sim_time_s(self) -> float:
        return self.latest.sim_time_s if self.latest is not None else -1.0


def log_tail(path: Path, chars: int = 2000) -> str:
    try:
        return path.read_text(errors="replace")[-chars:]
    except OSError:
        return f"<no {path.name}>"


def up_argv(endpoint: str, run_dir: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", "up", "--no-reference", "--zenoh-listen", endpoint,
            "--run-dir", str(run_dir), *extra]


def up_popen(argv: list[str], **kwargs) -> subprocess.Popen:
    """The launcher in a process group of its own: only it is ever signalled."""
    return subprocess.Popen(argv, cwd=REPO, start_new_session=True, **kwargs)


# ------------------------------------------------------------------- a. style killed
def test_style_killed_planner_misses_no_cycle_and_returns_to_base_weights(tmp_path):
    """SIGKILL the style service mid-run (lockstep): the planner keeps answering every step,
    and the plans carry base weights within TTL + 1 s of sim time of the last accepted
    decision (the TTL runs from the planner's receipt of that update)."""
    ttl = 3.0
    endpoint = free_endpoint()
    bus = busmod.open_session(listen=endpoint, connect=[])
    tap = Tap(bus)
    planner = spawn("planner", endpoint, "--weights-ttl-s", str(ttl), log_path=tmp_path / "planner.log")
    # every answer applied at once (the paper's stream): the test follows each decision to the planner
    style = spawn("style", endpoint, "--backend", "mock://", "--switch-after", "1", "--min-dwell-s", "0", log_path=tmp_path / "style.log")
    sim = None
    killed_at = None
    try:
        assert not bus.wait_alive(["planner", "style"], 60), log_tail(tmp_path / "planner.log")
        sim = spawn("sim", endpoint, "--duration", "12", "--camera-hz", "1", log_path=tmp_path / "sim.log")

        def style_in_force() -> bool:  # the 5 s decision accepted and applied by the planner
            return any(d.accepted and d.sim_time_s >= 5.0 for d in tap.decisions) and any(
                p.sim_time_s >= 5.0 and p.style for p in list(tap.plans.values())
            ) and tap.sim_time_s() >= 6.0

        wait_until(lambda: style_in_force() or sim.poll() is not None, 120, "the 5 s style decision in force")
        assert sim.poll() is None, "the episode ended before the style service was killed"
        kill_group(style)
        killed_at = tap.sim_time_s()
        assert sim.wait(120) == 0, log_tail(tmp_path / "sim.log")
        wait_until(lambda: tap.episodes, 5, "the episode summary")
    finally:
        stop(style)
        if sim is not None:
            stop(sim)
        planner_code = stop(planner)
        bus.close()
    assert planner_code == 0

    summary = tap.episodes[0]
    missed = [k for k in range(summary.steps) if k not in tap.plans]
    last_decision = max(d.sim_time_s for d in tap.decisions if d.accepted)
    after_kill = [tap.plans[k] for k in sorted(tap.plans) if tap.plans[k].sim_time_s > killed_at]
    base_from = next(p.sim_time_s for p in after_kill if p.weights == W.BASE_WEIGHTS and not p.style)
    latencies = [p.cycle_latency_ms for p in tap.plans.values()]
    print(
        f"\n[style killed] killed at t={killed_at:.1f} s; last accepted decision t={last_decision:.1f} s; "
        f"base weights from t={base_from:.1f} s: {base_from - killed_at:.1f} s after the kill, "
        f"{base_from - last_decision:.1f} s after the decision (TTL {ttl:.0f} s); planner cycles missed "
        f"{len(missed)} of {summary.steps}; deadline misses {summary.deadline_misses}; cycle latency "
        f"p50 {np.percentile(latencies, 50):.1f} ms, p99 {np.percentile(latencies, 99):.1f} ms"
    )
    assert not missed, f"steps without a plan: {missed[:20]}"
    assert summary.deadline_misses == 0
    assert summary.reason == "time_limit" and summary.steps == 120
    assert base_from - last_decision <= ttl + 1.0
    # and base weights from then on: the expired update never comes back
    assert all(p.weights == W.BASE_WEIGHTS and not p.style for p in after_kill if p.sim_time_s >= base_from)


# ----------------------------------------------------------- b. slow / hanging backend
def _style_against_realtime_sim(tmp_path: Path, style_args: list[str], duration_s: float,
                                after_episode=None) -> dict:
    """Style service (real-time clock) + real-time sim (no planner: the sim brakes on its
    fallback, which the style stream does not care about). Returns what the test saw."""
    endpoint = free_endpoint()
    bus = busmod.open_session(listen=endpoint, connect=[])
    tap = Tap(bus)
    watch = bus.watch_alive()
    style = spawn("style", endpoint, "--mode", "realtime", *style_args, log_path=tmp_path / "style.log")
    sim = None
    try:
        assert not watch.wait_for(["style"], 60), log_tail(tmp_path / "style.log")
        sim = spawn("sim", endpoint, "--mode", "realtime", "--duration", str(duration_s),
                    "--camera-hz", "1", log_path=tmp_path / "sim.log")
        assert sim.wait(duration_s + 90) == 0, log_tail(tmp_path / "sim.log")
        wait_until(lambda: tap.episodes, 5, "the episode summary")
        if after_episode is not None:
            after_episode(tap)
        time.sleep(0.3)  # a status published just now
        events = []
        while (event := watch.next_event(0.0)) is not None:
            events.append(event)
        alive_throughout = style.poll() is None and "style" in watch.alive() and not any(
            e.service == "style" and not e.alive for e in events
        )
        status = tap.statuses[-1]
        in_flight = status.requests - status.accepted - status.rejected
        t0 = time.monotonic()
        style.send_signal(signal.SIGTERM)
        try:
            code = style.wait(10)
        except subprocess.TimeoutExpired:
            code = None
        stop_s = time.monotonic() - t0
    finally:
        stop(style)
        if sim is not None:
            stop(sim)
        bus.close()
    return {"tap": tap, "status": status, "alive_throughout": alive_throughout, "events": events,
            "in_flight_at_sigterm": in_flight, "exit_code": code, "stop_s": stop_s}


def test_backend_slower_than_the_period_skips_ticks_and_never_overlaps(tmp_path):
    """mock://?latency_s=6 with a 5 s period (wall clock): the tick that finds a request in
    flight is skipped, never a second request; the service stays alive and stops on SIGTERM
    within 2 s even with a request in flight."""
    seen = _style_against_realtime_sim(
        tmp_path, ["--backend", "mock://?latency_s=6", "--period-s", "5"], duration_s=14.0
    )
    status, tap = seen["status"], seen["tap"]
    # at most one request in flight in every status the service ever published
    max_in_flight = max(s.requests - s.accepted - s.rejected for s in tap.statuses)
    latencies = [d.latency_s for d in tap.decisions]
    print(
        f"\n[slow backend] ticks {status.ticks}, requests {status.requests}, skipped {status.skipped}, "
        f"answered {status.accepted + status.rejected} (latency {', '.join(f'{x:.1f}' for x in latencies)} s), "
        f"max in flight {max_in_flight}; liveliness up throughout: {seen['alive_throughout']}; "
        f"SIGTERM with {seen['in_flight_at_sigterm']} request in flight: exit {seen['exit_code']} "
        f"in {seen['stop_s']:.2f} s"
    )
    assert status.skipped > 0
    assert status.requests <= status.ticks - status.skipped
    assert max_in_flight <= 1
    assert all(5.5 <= x <= 8.0 for x in latencies), latencies
    assert seen["alive_throughout"], seen["events"]
    assert seen["exit_code"] == 0 and seen["stop_s"] <= 2.0


def test_hanging_backend_requests_are_abandoned_and_counted(tmp_path):
    """mock://?hang=1 with --timeout-s 2: every request is abandoned after its timeout,
    counted (StyleStatus.abandoned, a 'timeout' rejection), and the service stays alive."""
    seen = _style_against_realtime_sim(
        tmp_path, ["--backend", "mock://?hang=1", "--timeout-s", "2", "--period-s", "3"], duration_s=8.0
    )
    status, tap = seen["status"], seen["tap"]
    print(
        f"\n[hanging backend] ticks {status.ticks}, requests {status.requests}, abandoned {status.abandoned}, "
        f"accepted {status.accepted}, rejections {status.rejections}; liveliness up throughout: "
        f"{seen['alive_throughout']}; SIGTERM: exit {seen['exit_code']} in {seen['stop_s']:.2f} s"
    )
    assert status.abandoned >= 2 and status.accepted == 0
    assert status.rejections.get("timeout", 0) == status.abandoned
    assert all(not d.accepted and d.rejection_reason.startswith("timeout") for d in tap.decisions)
    assert seen["alive_throughout"], seen["events"]
    assert seen["exit_code"] == 0 and seen["stop_s"] <= 2.0


# ---------------------------------------------------------------------- c. planner killed
def test_planner_killed_sim_brakes_on_fallback_and_resumes_with_a_new_planner(tmp_path):
    """SIGKILL the planner mid-run (lockstep, --fallback-after 3): after three missed
    deadlines the sim brakes at the fallback deceleration in its lane instead of holding the
    last control; a restarted planner picks the run up and it reaches the episode's end."""
    deadline_s, fallback_after, duration = 0.3, 3, 14.0
    endpoint = free_endpoint()
    bus = busmod.open_session(listen=endpoint, connect=[])
    tap = Tap(bus)
    planner = spawn("planner", endpoint, log_path=tmp_path / "planner.log")
    planner2 = sim = None
    try:
        assert not bus.wait_alive(["planner"], 60), log_tail(tmp_path / "planner.log")
        sim = spawn("sim", endpoint, "--duration", str(duration), "--camera-hz", "0",
                    "--deadline-s", str(deadline_s), "--fallback-after", str(fallback_after),
                    log_path=tmp_path / "sim.log")
        wait_until(lambda: tap.sim_time_s() >= 3.0, 120, "t = 3 s")
        kill_group(planner)
        planner.wait()
        kill_step = tap.latest.step
        wait_until(lambda: tap.latest.step >= kill_step + 25 or sim.poll() is not None, 60, "25 steps on fallback")
        restart_step = tap.latest.step
        planner2 = spawn("planner", endpoint, log_path=tmp_path / "planner2.log")
        assert sim.wait(180) == 0, log_tail(tmp_path / "sim.log")
        wait_until(lambda: tap.episodes, 5, "the episode summary")
    finally:
        if sim is not None:
            stop(sim)
        stop(planner)
        planner2_code = stop(planner2) if planner2 is not None else None
        bus.close()
    assert planner2_code == 0

    summary = tap.episodes[0]
    answered = sorted(tap.controls)
    last_old = max(k for k in answered if k <= kill_step)     # planner 1's last answer
    resumed = min(k for k in answered if k > last_old)        # planner 2's first
    gap = resumed - last_old - 1                              # steps nobody answered
    first_fallback = last_old + fallback_after                # the 3rd consecutive miss
    # scenes after the fallback took over, up to the planner's return
    window = [tap.scenes[k] for k in range(first_fallback + 1, resumed + 1)]
    t = np.array([s.sim_time_s for s in window])
    v = np.array([s.ego.speed_mps for s in window])
    decel = float(np.polyfit(t, v, 1)[0])
    held = tap.controls[last_old][1]
    steer = max(abs(s.ego.steering_rad) for s in window)
    lanes = {s.lane_index for s in window}
    after = [k for k in range(resumed, summary.steps) if k not in tap.controls]
    print(
        f"\n[planner killed] killed at step {kill_step}, restarted at step {restart_step}, answered again "
        f"from step {resumed}: {gap} steps unanswered; fallback from step {first_fallback}: speed "
        f"{v[0]:.1f} -> {v[-1]:.1f} m/s over {t[-1] - t[0]:.1f} s = {decel:.2f} m/s^2 (fallback "
        f"{FALLBACK_DECEL_MPS2:.1f}, held control was {held.accel_mps2:+.2f} m/s^2), max |steering| "
        f"{steer:.3f} rad, lanes {sorted(lanes)}; deadline misses {summary.deadline_misses} "
        f"(unanswered {gap}); steps unanswered after the restart {len(after)}; end: {summary.reason} "
        f"at step {summary.steps}"
    )
    assert gap >= 20 and len(window) >= 15
    assert abs(decel - FALLBACK_DECEL_MPS2) <= 0.25, v
    assert "safe fallback" in log_tail(tmp_path / "sim.log", 100_000)
    assert np.all(np.diff(v) <= 1e-3), v  # braking, never speeding up
    assert steer <= 0.1 and len(lanes) == 1
    # every unanswered step is a counted miss; the rest are the odd late answer at most
    assert gap <= summary.deadline_misses <= gap + 3
    assert not after, after[:20]  # the new planner answers every step: misses stop growing
    assert summary.reason == "time_limit" and summary.steps == int(duration * 10)


def test_up_stops_with_the_planners_name_when_it_is_killed(tmp_path):
    """SIGKILL the planner under `comdrive up`: the run ends at once, exit 1, the message and the
    partial summary name the planner, and none of the run's processes is left."""
    endpoint = free_endpoint()
    run_dir = tmp_path / "run"
    proc = up_popen(up_argv(endpoint, run_dir, "--no-viz", "--duration", "60"),
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        services = wait_for_services(proc, run_dir, {"planner", "style", "sim"})
        time.sleep(1.0)
        t0 = time.monotonic()
        assert send(services["planner"], signal.SIGKILL)
        _, err = proc.communicate(timeout=60)
        stop_s = time.monotonic() - t0
    finally:
        clean_up(proc, run_dir)
    message = next((line for line in err.splitlines() if line.startswith("comdrive up:")), "")
    left = services_left(run_dir)
    print(f"\n[up, planner killed] exit {proc.returncode} after {stop_s:.1f} s: {message!r}; "
          f"processes left: {len(left)}")
    assert proc.returncode == 1, err[-2000:]
    assert "service 'planner' exited with code -9" in message
    assert not left
    report = json.loads((run_dir / "summary.json").read_text())
    assert not report["complete"] and "service 'planner' exited with code -9" in report["end_reason"]


def test_up_keeps_driving_when_the_style_service_is_killed(tmp_path):
    """SIGKILL the style service under `comdrive up` once its 5 s decision is in force: the
    run finishes its episode with no deadline miss, the summary says when the service was lost,
    and the planner was on base weights within its TTL + 1 s of sim time after the loss."""
    ttl = 3.0
    stack = tmp_path / "stack.toml"
    stack.write_text(
        f'[[service]]\nname = "planner"\nargs = ["--planner", "fts", "--threads", "1", "--weights-ttl-s", "{ttl}"]\n\n'
        '[[service]]\nname = "style"\nargs = ["--backend", "mock://"]\nrequired = false\n\n'
        '[[service]]\nname = "sim"\nargs = ["--camera-hz", "1"]\n'
    )
    endpoint = free_endpoint()
    run_dir = tmp_path / "run"
    proc = up_popen(up_argv(endpoint, run_dir, "--stack", str(stack), "--duration", "16"),
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    bus = None
    try:
        bus = monitor_bus(proc, run_dir)  # the run's bus is authenticated: its read-only identity
        tap = Tap(bus)
        services = wait_for_services(proc, run_dir, {"planner", "style", "sim"})

        def style_in_force() -> bool:
            return any(p.sim_time_s >= 5.0 and p.style for p in list(tap.plans.values()))

        wait_until(lambda: style_in_force() or proc.poll() is not None, 180, "the 5 s style decision in force")
        assert send(services["style"], signal.SIGKILL)
        killed_at = tap.sim_time_s()
        out, err = proc.communicate(timeout=240)
    finally:
        clean_up(proc, run_dir)
        if bus is not None:
            bus.close()
    assert proc.returncode == 0, err[-3000:]
    report = json.loads((run_dir / "summary.json").read_text())
    lost = report["services_lost"]
    assert [e["service"] for e in lost] == ["style"], lost
    entry = lost[0]
    print(f"\n[up, style killed] killed at t={killed_at:.1f} s; launcher saw it at t={entry['sim_time_s']:.1f} s; "
          f"base weights from t={entry['base_weights_from_sim_time_s']} s ({entry['base_weights_after_s']} s "
          f"after the loss, TTL {ttl:g} s); deadline misses {report['deadline_misses']}; "
          f"steps {report['per_episode'][0]['steps']}")
    assert report["complete"] and report["end_reason"] == "completed"
    assert report["episodes"] == 1 and report["per_episode"][0]["steps"] == 160
    assert report["deadline_misses"] == 0
    assert entry["exit_code"] == -signal.SIGKILL and entry["sim_time_s"] >= killed_at - 0.5
    assert entry["base_weights_after_s"] is not None and entry["base_weights_after_s"] <= ttl + 1.0
    assert "lost: style exited with code -9" in out
    assert not services_left(run_dir)


def test_up_keeps_every_finished_episode_when_the_sim_is_killed(tmp_path):
    """Two episodes asked; SIGKILL the sim during the second: exit 1 naming the sim, and the
    partial summary holds the first episode in full."""
    endpoint = free_endpoint()
    run_dir = tmp_path / "run"
    proc = up_popen(up_argv(endpoint, run_dir, "--no-viz", "--no-style", "--episodes", "2", "--duration", "4"),
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    bus = None
    try:
        bus = monitor_bus(proc, run_dir)  # the run's bus is authenticated: its read-only identity
        tap = Tap(bus)
        services = wait_for_services(proc, run_dir, {"planner", "sim"})
        wait_until(lambda: tap.episodes and tap.latest is not None and tap.latest.seed != tap.episodes[0].seed
                   or proc.poll() is not None, 180, "the second episode")
        assert send(services["sim"], signal.SIGKILL)
        _, err = proc.communicate(timeout=120)
    finally:
        clean_up(proc, run_dir)
        if bus is not None:
            bus.close()
    assert proc.returncode == 1, err[-2000:]
    assert "service 'sim' exited with code -9" in err
    report = json.loads((run_dir / "summary.json").read_text())
    assert not report["complete"] and "service 'sim' exited with code -9" in report["end_reason"]
    assert report["episodes"] == 1 and report["episodes_requested"] == 2
    assert report["per_episode"][0]["steps"] == 40 and report["per_episode"][0]["seed"] == tap.episodes[0].seed
    assert not services_left(run_dir)


# ------------------------------------------------------------------ d. listener restart
def test_launcher_killed_takes_its_services_along(tmp_path):
    """Decision: the launcher is the listener and the owner of the run. If it dies — even
    by SIGKILL, when it cannot stop anyone — its services must not run on unobserved (the
    peers stay meshed without it, so a lockstep run would simply go on). Each child gets
    COMDRIVE_PARENT_PID and stops, as on SIGTERM, once it is re-parented
    (services.common.bus.watch_parent, polling every 0.5 s)."""
    endpoint = free_endpoint()
    run_dir = tmp_path / "run"
    proc = up_popen(up_argv(endpoint, run_dir, "--duration", "60"),
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    pids: dict = {}
    try:
        pids = wait_for_services(proc, run_dir, {"planner", "style", "viz", "sim"})
        # running, not still importing: a service notices its parent once its bus is up
        wait_until(lambda: "(lockstep)" in log_tail(run_dir / "sim.log", 100_000), 120,
                   "the sim's first episode", poll_s=0.2)
        time.sleep(2.0)
        t0 = time.monotonic()
        proc.kill()
        proc.wait()
        exited: dict[str, float] = {}
        deadline = t0 + 15.0
        while len(exited) < len(pids) and time.monotonic() < deadline:
            for name, pid in pids.items():
                if name not in exited and not is_running(pid):
                    exited[name] = time.monotonic() - t0
            time.sleep(0.05)
    finally:
        clean_up(proc, run_dir)  # whatever is left of this run: cleaned up, the assert below says so
    logs = {name: log_tail(run_dir / f"{name}.log", 4000) for name in pids}
    print("\n[launcher killed] services exited after: "
          + ", ".join(f"{n} {exited[n]:.1f} s" if n in exited else f"{n} STILL RUNNING" for n in sorted(pids)))
    assert set(exited) == set(pids), {n: logs[n][-800:] for n in pids if n not in exited}
    assert max(exited.values()) <= 5.0
    for name, text in logs.items():
        assert "parent process" in text and "is gone" in text, (name, text[-800:])
    assert not services_left(run_dir)


def test_peers_reconnect_when_the_listener_restarts(tmp_path):
    """Peer case, no launcher: this process is the listener the sim and the planner connect
    to. It closes its session and reopens one on the same endpoint 2 s later. Behaviour
    (eclipse-zenoh 1.x peers): the sim and the planner had meshed directly through gossip, so
    the lockstep run goes on while the listener is away (no deadline miss), and both
    re-connect to the configured endpoint when it is back (zenoh retries connect endpoints):
    the new session sees the scenes, the plans and the episodes' ends.
    The sim plays short episodes one after another until the test has seen, on the new
    session, an episode begin and end: the test does not depend on how fast the machine is."""
    gap_s, duration = 2.0, 5.0
    endpoint = free_endpoint()
    bus = busmod.open_session(listen=endpoint, connect=[])
    tap = Tap(bus)
    planner = spawn("planner", endpoint, log_path=tmp_path / "planner.log")
    sim = None
    bus2 = None
    try:
        assert not bus.wait_alive(["planner"], 60), log_tail(tmp_path / "planner.log")
        sim = spawn("sim", endpoint, "--episodes", "1000", "--duration", str(duration), "--camera-hz", "0",
                    log_path=tmp_path / "sim.log")
        wait_until(lambda: tap.sim_time_s() >= 3.0, 120, "t = 3 s")
        closed = tap.latest
        bus.close()
        time.sleep(gap_s)
        bus2 = busmod.open_session(listen=endpoint, connect=[])
        reopened = time.monotonic()
        tap2 = Tap(bus2)
        first_scene: list[SceneState] = []
        bus2.subscribe(SIM_SCENE, lambda scene: first_scene or first_scene.append(scene))
        reconnected = wait_until(lambda: bool(first_scene), 15.0)
        reconnect_s = time.monotonic() - reopened
        watch = bus2.watch_alive()
        alive_after = watch.wait_for(["planner", "sim"], 5.0)
        # an episode that began after the new session saw its first scene, and ended
        wait_until(lambda: len(tap2.episodes) >= 2, 240, "two episode ends on the new session")
    finally:
        sim_code = stop(sim) if sim is not None else None
        planner_code = stop(planner)
        bus.close()
        if bus2 is not None:
            bus2.close()
    assert planner_code == 0 and sim_code == 0, log_tail(tmp_path / "sim.log")
    first = first_scene[0]
    print(
        f"\n[listener restart] closed at step {closed.step}, reopened after {gap_s:.0f} s; scenes again after "
        f"{reconnect_s:.2f} s (first scene seen: step {first.step}, "
        f"{'the same' if first.episode_id == closed.episode_id else 'a later'} episode); liveliness missing "
        f"after reconnect: {sorted(alive_after) or 'none'}; episode ends seen {len(tap2.episodes)}, "
        f"deadline misses {[e.deadline_misses for e in tap2.episodes]}"
    )
    assert reconnected and reconnect_s <= 10.0
    # the run went on while the listener was away
    assert first.episode_id != closed.episode_id or first.step > closed.step + 10
    assert not alive_after
    assert all(e.deadline_misses == 0 for e in tap2.episodes)
    summary = tap2.episodes[1]
    assert summary.reason == "time_limit" and summary.steps == int(duration * 10)
    assert max(tap2.plans) >= summary.steps - 1
