"""A new episode is the scene's episode id changing, and nothing else: the tracker, and each
consumer that keeps state across scenes (planner, its style gate, style service, recorder, the
launcher's collector), resets on a new id and keeps its state when only step, sim time or seed
go back or change.
The diffusion proposer's history is checked in ``test_diffusion_proposer.py``, the real-time
held plan in ``test_realtime.py``."""

from __future__ import annotations

import collections
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import msgspec
import pytest

from services.common.contract.plan import PlanMessage
from services.common.contract.scene import Control, EpisodeSummary, EpisodeTracker, SceneState
from services.common.weights import BASE_WEIGHTS, Adjustment
from services.common.contract.style import WeightUpdate
from services.planner.core import PlanningCycle, make_proposer
from services.planner.service import PlannerService
from services.launch import secure_run
from services.planner.style_gate import DEFAULT_TTL_S
from services.sim.service import SimService
from services.viz.recording import Recorder
from tests.conftest import free_port, make_scene
from tests.procs import clean_up

REPO = Path(__file__).resolve().parents[1]


def _same_episode_going_back(scene: SceneState) -> SceneState:
    """``scene``'s episode at step 0, time 0, under another seed: no new episode."""
    return msgspec.structs.replace(scene, step=0, sim_time_s=0.0, seed=scene.seed + 1)


def _next_episode(scene: SceneState) -> SceneState:
    return msgspec.structs.replace(scene, episode_id="next")


def test_the_tracker_tells_a_new_id_and_nothing_else() -> None:
    tracker = EpisodeTracker()
    first = make_scene(step=5)
    assert tracker.is_new(first)  # the first scene opens an episode
    assert not tracker.is_new(msgspec.structs.replace(first, step=6, sim_time_s=0.6))
    assert not tracker.is_new(_same_episode_going_back(first))
    assert tracker.is_new(_next_episode(first))
    assert not tracker.is_new(_next_episode(first))
    assert tracker.episode_id == "next"


def test_a_scene_without_a_valid_episode_id_is_refused_at_decode() -> None:
    good = msgspec.msgpack.encode(make_scene(step=0))
    assert msgspec.msgpack.decode(good, type=SceneState).episode_id == "test"
    raw = msgspec.msgpack.decode(good)
    for bad in ("", "a b", "x" * 65, "id\n", 7):
        with pytest.raises(msgspec.ValidationError, match="episode_id"):
            msgspec.msgpack.decode(msgspec.msgpack.encode({**raw, "episode_id": bad}), type=SceneState)
    del raw["episode_id"]
    with pytest.raises(msgspec.ValidationError, match="episode_id"):
        msgspec.msgpack.decode(msgspec.msgpack.encode(raw), type=SceneState)


def test_the_sim_draws_a_new_id_at_every_reset() -> None:
    from services.sim.adapter import HighwaySim
    from services.sim.scenarios import get_scenario

    sim = HighwaySim(get_scenario("highway-4-2.0", duration=1.0), 1003, render=False)
    try:
        first = sim.reset()
        assert sim.step(None).episode_id == first.episode_id
        again = sim.reset()
        assert again.episode_id != first.episode_id and again.seed == first.seed
    finally:
        sim.close()


# ----------------------------------------------------------------- the planner and its gate
class _Sink:
    def __init__(self) -> None:
        self.items: list[Any] = []
        self.dropped: dict[str, int] = {}

    def put(self, item: Any) -> None:
        self.items.append(item)

    def drain(self) -> list[Any]:
        items, self.items = self.items, []
        return items


class _FakeBus:
    """Just enough of ``Bus`` for :class:`PlannerService` and :class:`StyleService` without zenoh."""

    def __init__(self) -> None:
        self.topics: dict[str, _Sink] = {}

    def _sink(self, topic, *_args, **_kwargs) -> _Sink:
        return self.topics.setdefault(topic.name, _Sink())

    queue = publisher = latest = inline = subscribe = _sink

    def queryable(self, topic, _handler) -> None:
        return None


def _update(seq: int) -> WeightUpdate:
    return WeightUpdate(seq=seq, sim_time_s=0.0, style="conservative",
                        adjustments=[Adjustment("w_lon", "I", 2.0)], source="test")


def test_the_planner_resets_its_cycle_and_gate_on_a_new_episode_id_only(monkeypatch) -> None:
    bus = _FakeBus()
    service = PlannerService(bus, PlanningCycle(make_proposer("fts")), "fts", DEFAULT_TTL_S)  # type: ignore[arg-type]
    resets = []
    real_reset = service.cycle.reset
    monkeypatch.setattr(service.cycle, "reset", lambda: (resets.append(1), real_reset()))
    first = make_scene(step=3)
    service.handle(first)
    assert len(resets) == 1  # the first scene opens an episode
    bus.topics["style/weights"].put(_update(1))
    service.handle(msgspec.structs.replace(first, step=4, sim_time_s=0.4))
    assert service.gate.seq == 1
    service.handle(_same_episode_going_back(first))  # step, time and seed go back: same episode
    assert len(resets) == 1 and service.gate.seq == 1
    service.handle(_next_episode(first))
    assert len(resets) == 2 and service.gate.seq == -1  # back to base weights
    assert len(bus.topics["planner/control"].items) == 4


def test_the_planner_answers_a_resent_scene_once_but_plans_a_new_episodes_same_step() -> None:
    bus = _FakeBus()
    service = PlannerService(bus, PlanningCycle(make_proposer("fts")), "fts", DEFAULT_TTL_S)  # type: ignore[arg-type]
    scene = make_scene(step=0)
    service.handle(scene)
    service.handle(scene)  # re-sent: answered again, not planned again
    assert service.cycles == 1 and len(bus.topics["planner/control"].items) == 2
    service.handle(_next_episode(scene))  # the same step and time of another episode
    assert service.cycles == 2


# ----------------------------------------------------------------- the style service
class _FakeStream:
    def __init__(self) -> None:
        self.clock_resets = 0

    def reset_clock(self) -> None:
        self.clock_resets += 1


def test_the_style_service_restarts_its_clock_on_a_new_episode_id_only() -> None:
    from services.style.service import StyleService

    stream = _FakeStream()
    service = StyleService(_FakeBus(), stream, "lockstep")  # type: ignore[arg-type]
    first = make_scene(step=30)
    service.on_scene(first)
    assert stream.clock_resets == 1
    service._frame = "a frame of this episode"  # type: ignore[assignment]
    service.on_scene(_same_episode_going_back(first))
    assert stream.clock_resets == 1 and service._frame is not None
    service.on_scene(_next_episode(first))
    assert stream.clock_resets == 2 and service._frame is None


# ----------------------------------------------------------------- the recorder
class _FakeRecordingStream:
    def __init__(self) -> None:
        self.texts: list[str] = []

    def set_time(self, *_args, **_kwargs) -> None:
        pass

    def log(self, _path: str, item: Any) -> None:
        text = getattr(item, "text", None)
        if text is not None:
            self.texts.append(str(text.as_arrow_array()[0]))


def test_the_recorder_logs_a_crash_once_per_episode_id() -> None:
    stream = _FakeRecordingStream()
    recorder = Recorder(stream)  # type: ignore[arg-type]
    crashed = msgspec.structs.replace(make_scene(step=5), crashed=True)
    recorder.log_scene(crashed)
    recorder.log_scene(_same_episode_going_back(crashed))  # still the crashed episode
    recorder.log_scene(_next_episode(crashed))
    assert [t.split(" (")[0] for t in stream.texts] == ["crashed at step 5", "crashed at step 5"]


# ----------------------------------------------------------------- the launcher's collector
class _Subscription:
    dropped: dict[str, int] = {}


class _SubscribingBus:
    def subscribe(self, _topic, _callback, **_options) -> _Subscription:
        return _Subscription()


def _plan(step: int) -> PlanMessage:
    return PlanMessage(step=step, sim_time_s=step / 10, candidates=[[(1.0, 0.0)]], costs={"C_total": [0.0]},
                       selected=0, weights=dict(BASE_WEIGHTS), style="", cycle_latency_ms=1.0, planner="fts")


def _summary(seed: int, steps: int) -> EpisodeSummary:
    return EpisodeSummary(scenario="highway-v0", seed=seed, steps=steps, sim_time_s=steps / 10, crashed=False,
                          offroad=False, deadline_misses=0, reason="time_limit")


def test_the_launchers_collector_tells_episodes_by_id_not_seed() -> None:
    """Two episodes of one seed, each from step 0: the n-th summary takes the n-th episode's
    scenes and plans, and only those."""
    from services.launch.collector import Collector

    collector = Collector(_SubscribingBus())  # type: ignore[arg-type]
    for episode, steps in (("first", 3), ("second", 2)):
        for step in range(steps):
            collector._on_scene(make_scene(step=step, episode_id=episode))
            collector._on_plan(_plan(step))
        collector._on_episode(_summary(1, steps))
    second_scenes, second_plans, second_wall = collector.take_episode(1)
    first_scenes, first_plans, first_wall = collector.take_episode(0)
    assert [(s.episode_id, s.step) for s in first_scenes] == [("first", 0), ("first", 1), ("first", 2)]
    assert [s.episode_id for s in second_scenes] == ["second", "second"]
    assert [p.step for p in first_plans] == [0, 1, 2] and [p.step for p in second_plans] == [0, 1]
    assert first_wall >= 0.0 and second_wall >= 0.0
    scenes, plans, wall = collector.take_episode(2)  # not begun: nothing
    assert scenes == [] and plans == [] and math.isnan(wall)


# ----------------------------------------------------------------- controls name their episode
def test_a_control_with_an_invalid_episode_id_is_refused_at_decode() -> None:
    raw = msgspec.msgpack.decode(msgspec.msgpack.encode(Control(step=3, accel_mps2=0.0, steering_rad=0.0)))
    assert msgspec.msgpack.decode(msgspec.msgpack.encode(raw), type=Control).episode_id == ""  # none stated
    for bad in ("a b", "x" * 65, "id\n", 7):
        with pytest.raises(msgspec.ValidationError, match="episode_id"):
            msgspec.msgpack.decode(msgspec.msgpack.encode({**raw, "episode_id": bad}), type=Control)


def test_the_planners_controls_carry_the_episode_of_the_scene_they_answer() -> None:
    bus = _FakeBus()
    service = PlannerService(bus, PlanningCycle(make_proposer("fts")), "fts", DEFAULT_TTL_S)  # type: ignore[arg-type]
    scene = make_scene(step=0)
    service.handle(scene)
    service.handle(scene)  # re-sent: the same stamped answer
    service.handle(_next_episode(scene))
    assert [c.episode_id for c in bus.topics["planner/control"].items] == ["test", "test", "next"]


def test_the_sim_sets_a_late_answer_to_the_previous_episode_aside_and_reports_a_forged_one() -> None:
    sim = SimService.__new__(SimService)  # only its control check: no bus, no highway-env
    sim.refused, sim._previous_episode_id = collections.Counter(), "ended"
    scene = msgspec.structs.replace(make_scene(step=0), episode_id="current")

    def control(step: int, episode_id: str) -> Control:
        return Control(step=step, accel_mps2=0.0, steering_rad=0.0, episode_id=episode_id)

    assert sim._answers(control(0, "current"), scene) and sim._answers(control(0, ""), scene)
    assert not sim._answers(control(299, "ended"), scene)  # the previous episode's last step
    assert not sim._answers(control(0, "invented"), scene)  # no episode this sim ran
    assert not sim._answers(control(4, "current"), scene)  # a step this episode has not reached
    assert not sim._answers(control(4, ""), scene)
    assert sim.refused == {"control_previous_episode": 1, "control_unknown_episode": 1, "control_ahead": 2}
    trust_report = secure_run.refusals([{"refused": dict(sim.refused)}], {}, {})
    assert trust_report["tampered"]
    assert set(trust_report["tamper_evidence"]) == {"sim control_unknown_episode", "sim control_ahead"}


@pytest.mark.slow
def test_a_run_of_several_episodes_is_not_taken_for_tampering(tmp_path) -> None:
    """The planner answers each episode's last scene, which the sim does not wait on: that late
    answer reaches the next episode and is set aside, not reported as tampering."""
    run_dir = tmp_path / "run"
    argv = [sys.executable, "-m", "services.cli", "up", "--scenario", "highway-4-2.0", "--planner", "fts",
            "--episodes", "3", "--duration", "2", "--no-viz", "--no-reference", "--run-dir", str(run_dir),
            "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"]
    proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        _, err = proc.communicate(timeout=240)
    finally:
        clean_up(proc, run_dir)
    assert proc.returncode == 0, err[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["complete"] and summary["episodes"] == 3
    assert not summary["tampered"], summary["tamper_evidence"]
    assert summary["success_rate"] == 1.0
    assert summary["refused"]["sim"].get("control_previous_episode", 0) >= 1  # the late answers came
