"""The services as real processes on loopback zenoh."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from services.common import bus as busmod
from services.common.contract.scene import EpisodeSummary, SceneState
from services.common.contract.style import WeightUpdate
from services.eval.closed_loop import run_episode
from services.sim.scenarios import get_scenario
from services.common.keyexprs import PLANNER_PLAN, PLANNER_WEIGHTS, SIM_CAMERA_LATEST, SIM_EPISODE, SIM_SCENE, STYLE_DECISION
from tests.conftest import LOCKSTEP_DEADLINE_S, free_endpoint, wait_until
from tests.procs import clean_up, kill_group, send, services_left, spawn, stop, wait_for_services

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[1]


def up_popen(*args: str, stdout=subprocess.PIPE, stderr=subprocess.PIPE) -> subprocess.Popen:
    """``comdrive up ARGS`` in a process group of its own (so that only it is ever signalled)."""
    return subprocess.Popen([sys.executable, "-m", "services.cli", "up", *args], cwd=REPO,
                            stdout=stdout, stderr=stderr, text=True, start_new_session=True)


def test_lockstep_stack_reproduces_the_in_process_run(tmp_path):
    """The bus must change nothing: same seed, same ego trajectory to 1e-6 m."""
    duration = 6.0
    endpoint = free_endpoint()
    bus = busmod.open_session(listen=endpoint, connect=[])
    scenes: dict[int, SceneState] = {}
    episodes: list[EpisodeSummary] = []
    bus.subscribe(SIM_SCENE, lambda s: scenes.setdefault(s.step, s), maxsize=4096)
    bus.subscribe(SIM_EPISODE, episodes.append)
    planner = spawn("planner", endpoint, "--planner", "fts", log_path=tmp_path / "planner.log")
    sim = None
    try:
        assert not bus.wait_alive(["planner"], 60), (tmp_path / "planner.log").read_text()
        # junk on the scene and weights topics while the run goes on: dropped and counted
        for payload in (b"\x00junk", b"\xc1", b""):
            bus.put_raw(bus.topic_key("sim/scene"), payload, busmod.encoding_tag(SceneState))
            bus.put_raw(bus.topic_key("style/weights"), payload, busmod.encoding_tag(WeightUpdate))
        sim = spawn("sim", endpoint, "--scenario", "highway-4-2.0", "--seed", "1003", "--duration", str(duration),
                    "--camera-hz", "0", "--deadline-s", str(LOCKSTEP_DEADLINE_S), log_path=tmp_path / "sim.log")
        assert wait_until(lambda: episodes, 120, poll_s=0.1), (tmp_path / "sim.log").read_text()[-2000:]
        weights = bus.query(PLANNER_WEIGHTS, timeout_s=5.0)
        assert weights is not None and weights.seq == -1  # no style: base weights
        assert episodes[0].deadline_misses == 0
        assert sim.wait(30) == 0
    finally:
        if sim is not None:
            stop(sim)
        planner_code = stop(planner)
        bus.close()
    assert planner_code == 0
    planner_log = (tmp_path / "planner.log").read_text()
    assert "dropped:" in planner_log and "'malformed'" in planner_log, planner_log[-1500:]

    record = run_episode(get_scenario("highway-4-2.0", duration=duration), 1003, "fts")
    stack_xy = np.array([[scenes[k].ego.x_m, scenes[k].ego.y_m] for k in sorted(scenes)])
    local_xy = np.stack([record.xs, record.ys], axis=1)
    assert stack_xy.shape == local_xy.shape == (int(duration * 10) + 1, 2)
    assert np.abs(stack_xy - local_xy).max() < 1e-6


def test_up_runs_the_stack_and_leaves_no_process(tmp_path):
    summary = tmp_path / "summary.json"
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "up", "--duration", "11", "--no-reference",
         "--zenoh-listen", free_endpoint(), "--run-dir", str(tmp_path / "run"), "--summary", str(summary)],
        cwd=REPO, capture_output=True, text=True, timeout=240,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(summary.read_text())
    assert report["episodes"] == 1 and report["deadline_misses"] == 0
    assert len(report["style_decisions"]) >= 2  # t = 0, 5, 10 s
    times = [d["sim_time_s"] for d in report["style_decisions"]]
    assert times[:2] == [0.0, 5.0]
    assert "style_ticks_skipped" in report and "style_rejections" in report
    assert "success" in proc.stdout and "style decisions" in proc.stdout
    assert report["complete"] and report["end_reason"] == "completed" and report["services_lost"] == []
    assert not services_left(tmp_path / "run")
    # the recording, read back: every part of the picture is there, one plan per step
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for chunk in RrdReader(report["recording"]).stream():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.to_record_batch().num_rows
    for path in ("/world/ego", "/world/agents", "/world/lanes/centerlines", "/world/plan/candidates",
                 "/world/plan/selected", "/camera", "/metrics/weights/w_coll", "/metrics/cost/C_total",
                 "/style/log"):
        assert rows.get(path, 0) > 0, (path, sorted(rows))
    assert rows["/world/plan/selected"] >= 100
    assert rows["/style/log"] == len(report["style_decisions"])


def test_killing_the_viz_does_not_stop_the_run(tmp_path):
    summary = tmp_path / "summary.json"
    run_dir = tmp_path / "run"
    proc = up_popen("--duration", "20", "--no-reference", "--no-style", "--zenoh-listen", free_endpoint(),
                    "--run-dir", str(run_dir), "--summary", str(summary))
    try:
        services = wait_for_services(proc, run_dir, {"planner", "viz", "sim"})
        assert send(services["viz"], signal.SIGKILL), "the run's viz is not running"
        stdout, stderr = proc.communicate(timeout=240)
    finally:
        clean_up(proc, run_dir)
    assert proc.returncode == 0, stderr[-2000:]
    assert "'viz' exited" in stderr and "the run goes on" in stderr
    report = json.loads(summary.read_text())
    assert report["episodes"] == 1 and report["per_episode"][0]["steps"] == 200
    assert report["complete"] and [e["service"] for e in report["services_lost"]] == ["viz"]
    assert report["services_lost"][0]["exit_code"] == -signal.SIGKILL
    assert not services_left(run_dir)


def test_up_names_the_service_that_failed(tmp_path):
    stack = tmp_path / "stack.toml"
    stack.write_text(
        '[[service]]\nname = "planner"\nargs = ["--weights-ttl-s", "-1"]\n\n'
        '[[service]]\nname = "sim"\n'
    )
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "up", "--stack", str(stack),
         "--zenoh-listen", free_endpoint(), "--run-dir", str(tmp_path / "run"), "--duration", "3"],
        cwd=REPO, capture_output=True, text=True, timeout=240,
    )
    assert proc.returncode == 1
    assert "service 'planner' exited with code 1" in proc.stderr
    assert "weights-ttl-s" in proc.stderr  # the service's own message comes along
    assert not services_left(tmp_path / "run")
    report = json.loads((tmp_path / "run" / "summary.json").read_text())  # partial, with the reason
    assert not report["complete"] and "service 'planner' exited with code 1" in report["end_reason"]
    assert report["episodes"] == 0 and report["per_episode"] == []


def test_bad_stack_file_fails_with_one_line(tmp_path):
    stack = tmp_path / "stack.toml"
    stack.write_text('[[service]]\nname = "radar"\n')
    proc = subprocess.run([sys.executable, "-m", "services.cli", "up", "--stack", str(stack)],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert "unknown service 'radar'" in proc.stderr and "Traceback" not in proc.stderr


def test_ctrl_c_stops_everything(tmp_path):
    run_dir = tmp_path / "run"
    proc = up_popen("--duration", "300", "--no-reference", "--zenoh-listen", free_endpoint(),
                    "--run-dir", str(run_dir))
    try:
        wait_for_services(proc, run_dir, {"planner", "style", "viz", "sim"})
        time.sleep(2.0)
        proc.send_signal(signal.SIGINT)  # our own launcher, not yet reaped
        _, err = proc.communicate(timeout=60)
    finally:
        clean_up(proc, run_dir)
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted" in err
    assert not services_left(run_dir)
    report = json.loads((run_dir / "summary.json").read_text())
    assert not report["complete"] and report["end_reason"] == "interrupted"


def test_style_decisions_reach_the_planner_and_expire_when_style_dies(tmp_path):
    """Decisions every 5 s sim time, each followed by those weights in force; SIGKILL the
    style service and the planner keeps driving, back on base weights after the TTL."""
    from services.common import weights as W
    from services.common.contract.plan import PlanMessage
    from services.common.contract.style import StyleDecision

    ttl = 3.0
    endpoint = free_endpoint()
    bus = busmod.open_session(listen=endpoint, connect=[])
    plans: dict[int, PlanMessage] = {}
    decisions: list[StyleDecision] = []
    latest: list[SceneState] = []
    bus.subscribe(PLANNER_PLAN, lambda p: plans.setdefault(p.step, p), maxsize=4096)
    bus.subscribe(STYLE_DECISION, decisions.append)
    bus.subscribe(SIM_SCENE, lambda s: latest.append(s), maxsize=4096)
    planner = spawn("planner", endpoint, "--weights-ttl-s", str(ttl), log_path=tmp_path / "planner.log")
    # every answer applied at once (the paper's stream): the test follows each decision to the planner
    style = spawn("style", endpoint, "--backend", "mock://", "--switch-after", "1", "--min-dwell-s", "0", log_path=tmp_path / "style.log")
    sim = None
    killed_at = None
    try:
        assert not bus.wait_alive(["planner", "style"], 60)
        sim = spawn("sim", endpoint, "--duration", "25", log_path=tmp_path / "sim.log")
        deadline = time.monotonic() + 180
        frame = None
        while time.monotonic() < deadline and sim.poll() is None:
            if frame is None and latest and latest[-1].sim_time_s >= 2.0:
                frame = bus.query(SIM_CAMERA_LATEST, timeout_s=5.0)
                assert frame is not None and frame.jpeg[:2] == b"\xff\xd8" and frame.width == 560
            if killed_at is None and latest and latest[-1].sim_time_s >= 11.0:
                kill_group(style)
                killed_at = latest[-1].sim_time_s
            time.sleep(0.02)
        assert sim.wait(30) == 0
    finally:
        stop(style)
        if sim is not None:
            stop(sim)
        planner_code = stop(planner)
        bus.close()
    assert planner_code == 0
    assert killed_at is not None
    accepted = [d for d in decisions if d.accepted]
    times = [d.sim_time_s for d in accepted]
    assert times[:3] == [0.0, 5.0, 10.0], times
    for d in accepted:
        expected = W.apply(W.BASE_WEIGHTS, d.adjustments)
        step = int(round(d.sim_time_s * 10))
        # the planner never waits: the answer lands after its wall-clock latency, which in
        # lockstep is a few sim steps later; within 3 s of sim time those weights are in force
        later = [plans[k] for k in range(step, step + 30) if k in plans]
        assert any(p.weights == expected and p.style == d.style for p in later), d
    last = max(times)
    steps = sorted(plans)
    assert steps == list(range(steps[0], steps[-1] + 1)), "planner missed a cycle"
    after = [plans[k] for k in steps if plans[k].sim_time_s > last + ttl + 1.0]  # TTL runs from receipt
    assert after and all(p.weights == W.BASE_WEIGHTS and p.style == "" for p in after)
    assert plans[steps[-1]].sim_time_s >= 24.9


def test_faulty_backend_never_applies_an_invalid_update(tmp_path):
    """A mock that answers malformed, unknown-weight and out-of-range answers: every such
    answer is rejected and counted with its reason, and no plan ever carries invalid weights."""
    from services.common import weights as W
    from services.common.contract.plan import PlanMessage
    from services.common.contract.style import StyleDecision

    endpoint = free_endpoint()
    bus = busmod.open_session(listen=endpoint, connect=[])
    plans: list[PlanMessage] = []
    decisions: list[StyleDecision] = []
    bus.subscribe(PLANNER_PLAN, plans.append, maxsize=8192)
    bus.subscribe(STYLE_DECISION, decisions.append)
    faults = "mock://?malformed=0.3&unknown_weight=0.2&out_of_range=0.2&seed=3"
    planner = spawn("planner", endpoint, log_path=tmp_path / "planner.log")
    style = spawn("style", endpoint, "--backend", faults, "--period-s", "1", log_path=tmp_path / "style.log")
    sim = None
    try:
        assert not bus.wait_alive(["planner", "style"], 60)
        sim = spawn("sim", endpoint, "--duration", "20", log_path=tmp_path / "sim.log")
        assert sim.wait(180) == 0
        time.sleep(0.5)
    finally:
        if sim is not None:
            stop(sim)
        stop(style)
        stop(planner)
        bus.close()
    rejected = [d for d in decisions if not d.accepted]
    accepted = [d for d in decisions if d.accepted]
    assert len(decisions) >= 15 and rejected and accepted
    codes = {d.rejection_reason.split(":")[0] for d in rejected}
    assert codes <= {"malformed_json", "unknown_weight", "out_of_range", "schema"} and len(codes) >= 2
    allowed = [W.BASE_WEIGHTS] + [W.apply(W.BASE_WEIGHTS, d.adjustments) for d in accepted if not d.held]
    for plan in plans:  # every set of weights ever in force was an accepted, applied one (or base)
        assert plan.weights in allowed
        assert plan.weights["w_coll"] >= W.BASE_WEIGHTS["w_coll"]
    assert "rejections" in (tmp_path / "style.log").read_text()
