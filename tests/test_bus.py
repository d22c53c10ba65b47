"""The bus layer against real zenoh sessions on loopback (random free ports).

Two sessions in this process talk over TCP; multi-process checks use ``subprocess`` (never
fork after ``zenoh.open``). Each test takes well under a few seconds.
"""

from __future__ import annotations

import json
import logging
import math
import os
import random
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import pytest

from services.common import bus as busmod
from services.common import keyexprs
from services.common.bus import Bus, BusConfig, BusConfigError, BusError, open_session
from services.common.contract import SCHEMA_VERSION
from services.common.contract.scene import AgentState, Control, EgoState, EpisodeSummary, LaneGeometry, SceneState
from services.common.contract.camera import CameraFrame
from services.common.contract.plan import PlanMessage, WeightsInForce
from services.common.contract.style import Preference, StyleDecision, StyleStatus, WeightUpdate
from services.common.weights import Adjustment, base_weights
from services.planner.candidates import selected_kind
from services.common.keyexprs import PLANNER_CONTROL, SIM_SCENE
from tests.conftest import bus_pair, free_port, wait_until
from tests.fuzzing import bit_mutate

REPO = Path(__file__).resolve().parents[1]
VEHICLE = "t"


@pytest.fixture
def pair(endpoint: str) -> Iterator[tuple[Bus, Bus]]:
    """(launcher-side bus listening on ``endpoint``, a bus connected to it)."""
    with bus_pair(endpoint, VEHICLE) as buses:
        yield buses


def wait_matched(pub: busmod.Publisher) -> None:
    assert wait_until(lambda: pub.matched), f"no subscriber matched {pub.key}"


# ----------------------------------------------------------------------- sample messages
def scene(step: int = 3) -> SceneState:
    return SceneState(
        scenario="highway-v0", seed=7, episode_id="test", step=step, sim_time_s=step * 0.1, dt_s=0.1,
        ego=EgoState(x_m=1.0, y_m=4.0, heading_rad=0.01, speed_mps=25.0),
        agents=[AgentState(id=2, x_m=30.0, y_m=4.0, heading_rad=0.0, speed_mps=22.0,
                           vx_mps=22.0, vy_mps=0.0)],
        lanes=[LaneGeometry.from_points(id="0>1#1", points=[(0.0, 4.0), (100.0, 4.0)],
                            width_m=4.0, speed_limit_mps=30.0)],
        ego_lane=0, target_x_m=200.0, target_y_m=4.0, speed_min_mps=20.0, speed_max_mps=30.0,
    )


ADJ = [Adjustment(weight="w_lon", level="III", factor=0.5)]

SAMPLES: dict[str, msgspec.Struct] = {
    "SceneState": scene(),
    "Control": Control(step=3, accel_mps2=-1.5, steering_rad=0.02),
    "CameraFrame": CameraFrame(step=3, sim_time_s=0.3, jpeg=b"\xff\xd8" + bytes(range(256)),
                               width=560, height=560),
    "EpisodeSummary": EpisodeSummary(scenario="highway-v0", seed=7, steps=300, sim_time_s=30.0,
                                     crashed=False, offroad=False, deadline_misses=2,
                                     reason="time_limit"),
    "PlanMessage": PlanMessage(
        step=3, sim_time_s=0.3, candidates=[[(2.5, 0.0), (5.0, 0.1)], [(2.0, 0.0), (4.0, -0.2)]],
        costs={"c_coll": [0.0, 1.0], "C_total": [1.2, 6.3]}, selected=0,
        weights=base_weights(), style="conservative", cycle_latency_ms=41.5, planner="ddim",
    ),
    "WeightUpdate": WeightUpdate(seq=4, sim_time_s=20.0, style="conservative",
                                 adjustments=ADJ, source="style/mock"),
    "StyleDecision": StyleDecision(
        seq=4, sim_time_s=20.0, style="conservative", adjustments=ADJ, rationale="dense traffic",
        backend="mock", model="mock-1", prompt_hash="ab12", latency_s=0.8,
        raw_answer='{"style": "conservative"}', question="how to drive?", accepted=True,
    ),
    "WeightsInForce": WeightsInForce(weights=base_weights(), style="conservative", seq=4,
                                     age_s=1.5),
    "StyleStatus": StyleStatus(sim_time_s=20.0, ticks=5, requests=4, skipped=1, abandoned=0,
                               accepted=3, rejected=1, rejections={"out_of_range": 1}, backend="mock://"),
    "Preference": Preference(seq=2, text="in a hurry"),
}
TYPES = {name: type(msg) for name, msg in SAMPLES.items()}


# ------------------------------------------------------------------------------ keyexprs
def test_keys_and_registry() -> None:
    assert keyexprs.key("ego", "sim", "scene") == "comdrive/@v1/ego/sim/scene"
    assert keyexprs.alive_key("ego", "planner") == "comdrive/@v1/ego/alive/planner"
    assert keyexprs.service_from_alive_key("comdrive/@v1/ego/alive/planner") == "planner"
    assert keyexprs.service_from_alive_key("comdrive/@v1/ego/sim/scene") is None
    assert keyexprs.wildcard() == "comdrive/@v1/**"
    for bad in ("", "Ego", "a/b", "x*", "a b", "$"):
        with pytest.raises(keyexprs.KeyExprError):
            keyexprs.key(bad, "sim", "scene")
    with pytest.raises(keyexprs.KeyExprError):
        keyexprs.key("ego", "alive", "x")  # reserved chunk
    with pytest.raises(keyexprs.KeyExprError, match="unknown topic"):
        keyexprs.topic_key("sim/nope")
    assert set(TYPES) == {t.message_type for t in keyexprs.TOPICS.values()}
    assert keyexprs.topic_for_key("comdrive/@v1/car2/planner/plan").message_type == "PlanMessage"
    table = keyexprs.markdown_table()
    for topic in keyexprs.TOPICS.values():
        assert f"`{topic.key()}`" in table and topic.message_type in table
    assert len(table.strip().splitlines()) == 2 + len(keyexprs.TOPICS) + 1


def test_wire_validation() -> None:
    with pytest.raises(ValueError, match="finite"):
        Control(step=1, accel_mps2=math.nan, steering_rad=0.0)
    good = SAMPLES["PlanMessage"]
    with pytest.raises(ValueError, match="C_total"):
        msgspec.structs.replace(good, costs={"c_coll": [0.0, 1.0]})
    with pytest.raises(ValueError, match="2 candidates"):
        msgspec.structs.replace(good, costs={"C_total": [1.0]})
    with pytest.raises(ValueError, match="out of range"):
        msgspec.structs.replace(good, selected=2)
    with pytest.raises(ValueError, match="escape_count 1 out of range"):  # no room beside the fallback
        msgspec.structs.replace(good, fallback_count=1, escape_count=1)
    three = msgspec.structs.replace(good, candidates=good.candidates * 2, selected=2, fallback_count=1,
                                    escape_count=2, costs={k: v * 2 for k, v in good.costs.items()})
    assert selected_kind(three) == "escape"  # [own, escape, escape, fallback]
    assert selected_kind(msgspec.structs.replace(three, selected=3)) == "fallback"
    assert selected_kind(msgspec.structs.replace(three, selected=0)) == "own"
    with pytest.raises(ValueError, match="JPEG"):
        CameraFrame(step=0, sim_time_s=0.0, jpeg=b"PNG", width=1, height=1)
    with pytest.raises(ValueError, match="style"):
        WeightUpdate(seq=0, sim_time_s=0.0, style="sporty", adjustments=[], source="x")
    with pytest.raises(ValueError, match="accepted"):
        msgspec.structs.replace(SAMPLES["StyleDecision"], rejection_reason="bad json")
    # Pure codec, no bus: the tag carries type name and schema version.
    payload, tag = busmod.encode(SAMPLES["Control"])
    assert tag == f"application/msgpack;Control/v{SCHEMA_VERSION}"
    assert busmod.decode(Control, payload, tag) == SAMPLES["Control"]


# --------------------------------------------------------------------------- config
def test_deploy_configs_parse() -> None:
    for name in ("zenoh-peer.json5", "zenoh-client.json5"):
        path = str(REPO / "deploy" / name)
        config = BusConfig.resolve(config_path=path)
        zconf = config.to_zenoh()
        assert json.loads(zconf.get_json("scouting/multicast/enabled")) is False
    client = BusConfig.resolve(config_path=str(REPO / "deploy" / "zenoh-client.json5")).to_zenoh()
    assert json.loads(client.get_json("mode")) == "client"
    assert json.loads(client.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_peer_file_opens_with_overrides(endpoint: str) -> None:
    path = str(REPO / "deploy" / "zenoh-peer.json5")
    with open_session(path, listen=endpoint, connect=[]) as a, \
            open_session(path, connect=[endpoint]) as b:
        pub = a.publisher(PLANNER_CONTROL)
        sub = b.queue(PLANNER_CONTROL)
        wait_matched(pub)
        pub.put(SAMPLES["Control"])
        assert sub.get(timeout_s=5.0) == SAMPLES["Control"]


def test_bad_config_is_one_clear_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', ")
    with pytest.raises(BusConfigError) as err:
        open_session(str(bad))
    assert "bad.json5" in str(err.value) and "\n" not in str(err.value)
    unknown = tmp_path / "unknown.json5"
    unknown.write_text("{ mode: 'peer', bogus: 1 }")
    with pytest.raises(BusConfigError, match="bogus"):
        open_session(str(unknown))
    with pytest.raises(BusConfigError, match="not found"):
        open_session(str(tmp_path / "missing.json5"))
    monkeypatch.setenv(busmod.ENV_CONFIG, str(bad))  # the environment is honoured too
    with pytest.raises(BusConfigError, match="bad.json5"):
        open_session()


def test_busy_listen_port_is_one_clear_line(endpoint: str) -> None:
    with open_session(listen=endpoint, connect=[]):
        with pytest.raises(BusError) as err:
            open_session(listen=endpoint, connect=[])
    assert "\n" not in str(err.value) and endpoint in str(err.value)


# --------------------------------------------------------------------------- pub / sub
def test_round_trip_every_wire_type(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    for name, msg in SAMPLES.items():
        key = a.key("test", name.lower())
        sub = b.queue(key, msg_type=type(msg))
        pub = a.publisher(key, msg_type=type(msg))
        wait_matched(pub)
        assert pub.put(msg)
        assert sub.get(timeout_s=5.0) == msg, name
    # and on the registry's own keys (type checked against the registry)
    for topic in keyexprs.TOPICS.values():
        if topic.kind == "pub":
            a.publisher(topic.key(VEHICLE), msg_type=TYPES[topic.message_type])
    with pytest.raises(TypeError, match="carries SceneState"):
        a.publisher(a.topic_key("sim/scene"), msg_type=Control)
    with pytest.raises(TypeError, match="publishes Control"):
        wrong = SAMPLES["SceneState"]
        a.publisher(a.key("test", "x"), msg_type=Control).put(wrong)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="outside"):
        a.latest("comdrive/x", msg_type=Control)


def test_wildcard_and_three_peer_mesh(endpoint: str) -> None:
    """Launcher listens; two peers connect to it and still reach each other; @v1/** matches."""
    with open_session(listen=endpoint, connect=[], vehicle=VEHICLE) as hub, \
            open_session(connect=[endpoint], vehicle=VEHICLE) as p1, \
            open_session(connect=[endpoint], vehicle=VEHICLE) as p2:
        everything = hub.queue(keyexprs.wildcard(), msg_type=Control)
        direct = p2.queue(PLANNER_CONTROL)
        pub = p1.publisher(PLANNER_CONTROL)
        assert wait_until(lambda: pub.matched)

        def both_reached() -> bool:  # until both subscribers' declarations have reached p1
            pub.put(SAMPLES["Control"])
            return len(direct) > 0 and len(everything) > 0

        wait_until(both_reached, 10.0, what="a sample to reach both subscribers", poll_s=0.05)
        assert direct.get(timeout_s=5.0) == SAMPLES["Control"]
        assert everything.get(timeout_s=5.0) == SAMPLES["Control"]
        hub.close()
        p1.put_raw(p1.key("x", "y"), b"after hub closed", "text/plain")  # peers still fine


def test_latest_returns_only_newest(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    key = a.topic_key("planner/control")
    latest = b.latest(key, msg_type=Control)
    pub = a.publisher(key, block=True, msg_type=Control)
    wait_matched(pub)
    assert latest.get() is None and latest.wait(0.05) is None
    for step in range(50):
        pub.put(Control(step=step, accel_mps2=0.0, steering_rad=0.0))
    assert wait_until(lambda: latest.accepted == 50)
    assert latest.get().step == 49
    assert latest.get() is None  # nothing newer
    assert latest.peek().step == 49
    threading.Timer(0.1, pub.put, [Control(step=50, accel_mps2=0.0, steering_rad=0.0)]).start()
    assert latest.wait(5.0).step == 50


def test_malformed_payloads_dropped_and_counted(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    key = a.topic_key("sim/scene")
    sub = b.queue(key, msg_type=SceneState)
    pub = a.publisher(key, msg_type=SceneState)
    wait_matched(pub)
    tag = busmod.encoding_tag(SceneState)
    good = msgspec.msgpack.encode(scene())
    nan_scene = msgspec.msgpack.encode(
        msgspec.structs.asdict(scene()) | {"sim_time_s": math.nan}
    )
    control_payload, control_tag = busmod.encode(SAMPLES["Control"])
    bad = [
        (good[:-3], tag, "malformed"),  # truncated
        (b"\xc1", tag, "malformed"),
        (good, "application/json", "encoding"),
        (good, "application/msgpack", "encoding"),
        (good, control_tag, "type"),
        (good, "application/msgpack;SceneState/v99", "version"),
        (control_payload, tag, "invalid"),          # another type's payload under our tag
        (nan_scene, tag, "invalid"),                # NaN
        (msgspec.msgpack.encode([1, 2, 3]), tag, "invalid"),
        (b"", tag, "malformed"),                    # an empty PUT is not taken for a DELETE
    ]
    for payload, enc, _ in bad:
        a.put_raw(key, payload, enc)
    a._session.delete(key)
    bad.append((b"", "", "delete"))
    pub.put(scene(step=11))
    assert sub.get(timeout_s=5.0) == scene(step=11)  # valid messages still arrive
    expected: dict[str, int] = {}
    for _, _, kind in bad:
        expected[kind] = expected.get(kind, 0) + 1
    assert wait_until(lambda: sub.received == len(bad) + 1)
    assert sub.dropped == expected
    assert sub.accepted == 1
    assert b.dropped() == {key: expected}


def test_queue_overflow_and_callback_variant(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    key = a.topic_key("style/weights")
    q = b.queue(key, maxsize=3, msg_type=WeightUpdate)
    seen: list[int] = []
    done = threading.Event()

    def on_update(msg: WeightUpdate) -> None:
        if msg.seq == 2:
            raise RuntimeError("handler bug")  # logged, counted, delivery goes on
        seen.append(msg.seq)
        if msg.seq == 9:
            done.set()

    cb = b.subscribe(key, on_update, msg_type=WeightUpdate)
    pub = a.publisher(key, msg_type=WeightUpdate)  # an event topic: congestion control BLOCK
    wait_matched(pub)
    for seq in range(10):
        pub.put(msgspec.structs.replace(SAMPLES["WeightUpdate"], seq=seq))
    assert done.wait(5.0)
    assert seen == [0, 1, 3, 4, 5, 6, 7, 8, 9] and cb.callback_errors == 1
    assert wait_until(lambda: q.received == 10)
    assert [m.seq for m in q.drain()] == [7, 8, 9]
    assert q.dropped == {"overflow": 7}


def test_inline_handler_runs_on_the_callback_thread_in_order_and_survives_its_errors(
        pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    key = a.topic_key("sim/scene")
    seen: list[int] = []
    threads: set[int] = set()
    done = threading.Event()

    def on_scene(msg: SceneState) -> None:
        threads.add(threading.get_ident())
        if msg.step == 2:
            raise RuntimeError("handler bug")  # logged, counted, delivery goes on
        seen.append(msg.step)
        if msg.step == 9:
            done.set()

    sub = b.inline(key, on_scene, msg_type=SceneState)
    pub = a.publisher(key, block=True, msg_type=SceneState)
    wait_matched(pub)
    for step in range(10):
        pub.put(scene(step=step))
    b.put_raw(key, b"\xc1 not msgpack", busmod.encoding_tag(SceneState))
    assert done.wait(5.0)
    assert seen == [0, 1, 3, 4, 5, 6, 7, 8, 9] and sub.handler_errors == 1
    assert threading.get_ident() not in threads and len(threads) == 1
    assert wait_until(lambda: sub.received == 11)
    assert sub.accepted == 10 and sub.dropped == {"malformed": 1}


def test_fuzz_never_raises_and_counts_everything(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    key = a.topic_key("sim/scene")
    sub = b.queue(key, maxsize=10_000, msg_type=SceneState)
    pub = a.publisher(key, msg_type=SceneState)
    wait_matched(pub)
    rng = random.Random(1234)
    tag = busmod.encoding_tag(SceneState)
    seeds = [msgspec.msgpack.encode(scene(step=s)) for s in range(5)]
    tags = [tag, tag, tag, "application/msgpack;SceneState/v99", "application/msgpack;Control/v0",
            "text/plain", "", "application/msgpack;", "zenoh/bytes"]

    n_payloads = 2400
    for i in range(n_payloads):
        r = rng.random()
        if r < 0.05:
            payload, enc = rng.choice(seeds), tag  # valid
        elif r < 0.25:
            payload, enc = os.urandom(rng.randint(0, 300)), rng.choice(tags)
        else:
            payload, enc = bit_mutate(rng, rng.choice(seeds)), rng.choice(tags)
        a.put_raw(key, payload, enc)
    assert wait_until(lambda: sub.received == n_payloads, timeout_s=20.0), sub.received
    dropped = sub.dropped
    assert "error" not in dropped, dropped  # every failure was an expected kind
    assert set(dropped) <= set(busmod.DROP_KINDS)
    assert sub.accepted + sum(dropped.values()) == n_payloads
    accepted = sub.drain()
    assert len(accepted) == sub.accepted >= 50
    assert all(isinstance(m, SceneState) and math.isfinite(m.sim_time_s) for m in accepted)


# ---------------------------------------------------------------------------- queries
def test_queryable_round_trip(pair: tuple[Bus, Bus], caplog: pytest.LogCaptureFixture) -> None:
    a, b = pair
    key = a.topic_key("planner/weights")
    state: dict[str, WeightsInForce | None] = {"w": None}
    caller_threads: set[str] = set()

    def handler() -> WeightsInForce | None:
        caller_threads.add(threading.current_thread().name)
        return state["w"]

    a.queryable(key, handler)
    wait_until(lambda: b.query(key, timeout_s=2.0, msg_type=WeightsInForce) is None and caller_threads, 10.0,
               what="the queryable's declaration to reach the querier")
    assert b.query(key, timeout_s=2.0, msg_type=WeightsInForce) is None  # handler has nothing yet
    state["w"] = SAMPLES["WeightsInForce"]
    assert b.query(key, timeout_s=2.0, msg_type=WeightsInForce) == SAMPLES["WeightsInForce"]
    assert a.query(key, timeout_s=2.0, msg_type=WeightsInForce) == SAMPLES["WeightsInForce"]  # same session
    assert caller_threads == {f"bus-q {key}"}  # handler ran on the bus worker, not zenoh's
    # wrong reply type is caught on both ends; no queryable answers quickly with None
    assert b.query(key, timeout_s=2.0, msg_type=Control) is None
    assert b.dropped() == {"<query replies>": {"type": 1}}
    start = time.monotonic()
    assert b.query(b.key("nobody", "here"), timeout_s=30.0, msg_type=Control) is None
    assert time.monotonic() - start < 15.0  # at once, not at the timeout (a generous bound: load cannot reach it)

    broken_calls: list[str] = []

    def broken() -> CameraFrame:
        broken_calls.append(threading.current_thread().name)
        raise RuntimeError("camera exploded")

    cam_key = a.topic_key("sim/camera_latest")
    a.queryable(cam_key, broken)
    with caplog.at_level(logging.DEBUG, logger="services.common.bus.session"):
        wait_until(lambda: b.query(cam_key, timeout_s=2.0, msg_type=CameraFrame) is None and broken_calls, 10.0,
                   what="the raising handler to be asked")
    # None because the handler raised, and said so in an error reply: not because nobody answered
    replies = [r.getMessage() for r in caplog.records if r.name == "services.common.bus.session"]
    assert any("error reply" in m and "camera exploded" in m for m in replies), replies
    assert broken_calls[0] == f"bus-q {cam_key}"


# -------------------------------------------------------------------------- liveliness
def test_liveliness_appear_and_disappear(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    watch = a.watch_alive()
    token = b.declare_alive("sim")
    b.declare_alive("planner")
    assert a.wait_alive(["sim", "planner"], timeout_s=5.0) == set()
    assert a.wait_alive(["sim", "style"], timeout_s=0.2) == {"style"}
    token.undeclare()
    assert wait_until(lambda: "sim" in watch.gone())
    events = []
    while (event := watch.next_event(0.0)) is not None:
        events.append((event.service, event.alive))
    assert ("sim", True) in events and ("planner", True) in events and events[-1] == ("sim", False)
    b.close()  # a closed session takes its tokens with it
    assert wait_until(lambda: watch.alive() == set())
    assert watch.gone() == {"sim", "planner"}


# ---------------------------------------------------------------------- close / processes
def test_close_is_idempotent(endpoint: str) -> None:
    bus = open_session(listen=endpoint, connect=[])
    pub = bus.publisher(bus.key("test", "x"), msg_type=Control)
    latest = bus.latest(bus.key("test", "x"), msg_type=Control)
    bus.subscribe(bus.key("test", "y"), lambda _m: None, msg_type=Control)
    bus.queryable(bus.key("test", "q"), lambda: None)
    bus.declare_alive("sim")
    bus.close()
    bus.close()
    assert bus.closed
    assert pub.put(SAMPLES["Control"]) is False
    assert latest.wait(0.01) is None
    with pytest.raises(BusError, match="closed"):
        bus.latest(bus.key("test", "x"), msg_type=Control)
    assert not [t for t in threading.enumerate() if t.name.startswith("bus-")]
    with open_session(listen=f"tcp/127.0.0.1:{free_port()}", connect=[]) as other:
        other.close()  # inside the with: exiting closes it again, harmlessly


CHILD = textwrap.dedent("""
    import sys, threading
    from services.common.bus import open_session, install_signal_handlers
    from services.common.contract.scene import Control
    mode, endpoint = sys.argv[1], sys.argv[2]
    stop = threading.Event()
    install_signal_handlers(stop)
    bus = open_session(connect=[endpoint], vehicle="t")
    bus.latest(bus.key("planner", "control"), msg_type=Control)
    bus.subscribe(bus.key("test", "y"), lambda m: None, msg_type=Control)
    bus.queryable(bus.key("test", "q"), lambda: None)
    bus.declare_alive("child")
    print("ready", flush=True)
    if mode in ("stdin", "noclose"):
        sys.stdin.read()
    else:  # polled, as the services' main loops wait (0.05-0.1 s at a time)
        for _ in range(150):
            if stop.wait(0.2):
                break
    if mode != "noclose":  # noclose: the atexit safety net must close it
        bus.close()
    print("closed", flush=True)
""")


def _start_child(mode: str, endpoint: str) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop(busmod.ENV_CONFIG, None)
    return subprocess.Popen(
        [sys.executable, "-c", CHILD, mode, endpoint], cwd=REPO, env=env, text=True,
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )


@pytest.fixture
def children() -> Iterator[list[subprocess.Popen[str]]]:
    """Child processes to kill if a test fails midway (none may outlive the test)."""
    procs: list[subprocess.Popen[str]] = []
    yield procs
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)


@pytest.mark.slow  # child processes
def test_processes_exit_promptly_and_deaths_are_seen(
    endpoint: str, children: list[subprocess.Popen[str]]
) -> None:
    def _child(mode: str, endpoint: str) -> subprocess.Popen[str]:
        proc = _start_child(mode, endpoint)
        children.append(proc)
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        return proc

    with open_session(listen=endpoint, connect=[], vehicle="t") as launcher:
        watch = launcher.watch_alive()
        # 1. normal close: the process exits promptly
        proc = _child("stdin", endpoint)
        assert watch.wait_for(["child"], 5.0) == set()
        start = time.monotonic()
        out, err = proc.communicate("", timeout=10)
        assert proc.returncode == 0, err
        assert "closed" in out and time.monotonic() - start < 5.0
        assert wait_until(lambda: "child" not in watch.alive())
        # 1b. forgot to close: the bus's atexit hook closes it, no hang at exit
        proc = _child("noclose", endpoint)
        out, err = proc.communicate("", timeout=10)
        assert proc.returncode == 0, err
        # 2. SIGTERM: the signal handler stops the main loop, the bus closes, exit 0
        proc = _child("signal", endpoint)
        assert watch.wait_for(["child"], 5.0) == set()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0 and "closed" in out, err
        # 3. killed outright: the launcher sees the service go away
        proc = _child("signal", endpoint)
        assert watch.wait_for(["child"], 5.0) == set()
        proc.kill()
        proc.wait(timeout=10)
        assert wait_until(lambda: "child" not in watch.alive(), timeout_s=12.0)


def test_an_oversize_message_is_refused_by_its_publisher(pair: tuple[Bus, Bus]) -> None:
    """Checked when it is encoded: a receiver would drop it anyway, so it is never sent."""
    a, b = pair
    key = a.topic_key("style/decision")
    sub = b.queue(key, msg_type=StyleDecision)
    pub = a.publisher(key, msg_type=StyleDecision)
    wait_matched(pub)
    huge = msgspec.structs.replace(SAMPLES["StyleDecision"], raw_answer="x" * (busmod.MAX_PAYLOAD_BYTES + 1))
    assert pub.put(huge) is False and pub.refused == 1 and pub.sent == 0
    with pytest.raises(busmod.PayloadTooLarge, match="over the 1048576 bytes limit"):
        busmod.encode_checked(huge)
    assert pub.put(SAMPLES["StyleDecision"]) is True
    assert sub.get(timeout_s=5.0) == SAMPLES["StyleDecision"]
    assert sub.received == 1  # the oversize one never reached the wire


def test_zenohs_receive_limit_is_set(tmp_path: Path) -> None:
    """zenoh's own rx limit (1 GiB by default) is cut to the largest ComDrive payload plus
    framing, for the defaults and for a config file that leaves it at its default; a file's
    smaller limit is kept."""
    key = "transport/link/rx/max_message_size"
    config = busmod.BusConfig.resolve(listen="tcp/127.0.0.1:0").to_zenoh()
    assert int(config.get_json(key)) == busmod.ZENOH_RX_MAX_MESSAGE_BYTES
    assert busmod.ZENOH_RX_MAX_MESSAGE_BYTES >= busmod.IMAGE_PAYLOAD_BYTES
    plain = tmp_path / "peer.json5"
    plain.write_text('{ mode: "peer" }')
    assert int(busmod.BusConfig.resolve(str(plain)).to_zenoh().get_json(key)) == busmod.ZENOH_RX_MAX_MESSAGE_BYTES
    small = tmp_path / "small.json5"
    small.write_text('{ mode: "peer", transport: { link: { rx: { max_message_size: 100000 } } } }')
    assert int(busmod.BusConfig.resolve(str(small)).to_zenoh().get_json(key)) == 100000
