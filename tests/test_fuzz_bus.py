"""Fuzzing the bus: >= 10,000 malformed payloads into every message type, over two real zenoh
sessions on loopback; nothing escapes, every drop is counted by kind, the valid messages
interleaved with the garbage all arrive, in order.

Seeded RNGs (reproducible, no hypothesis shrinking time): every run feeds the same inputs.
The test asserts its counts and prints them (``pytest -s`` shows them); the helpers shared
by the fuzz tests are in ``tests/fuzzing.py``.
"""

from __future__ import annotations

import collections
import math
import random
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import msgspec
import pytest

from services.common import bus as busmod
from services.common import weights as W
from services.common.bus import Bus
from services.common.contract import SCHEMA_VERSION
from services.common.contract.scene import (
    AgentState,
    Control,
    EgoState,
    EpisodeSummary,
    LaneGeometry,
    SceneState,
)
from services.common.weights import Adjustment
from services.common.contract.camera import MAX_IMAGE_BYTES, CameraFrame
from services.common.contract.plan import PlanMessage, WeightsInForce
from services.common.contract.style import Preference, StyleDecision, StyleStatus, WeightUpdate
from services.common.keyexprs import PLANNER_PLAN
from tests.conftest import bus_pair, free_endpoint, jpeg_claiming, tiny_jpeg, wait_until
from tests.fuzzing import VEHICLE, bit_mutate, random_text, report


pytestmark = pytest.mark.slow  # fuzzing: tens of thousands of inputs, real zenoh sessions


# ================================================================================== bus
@pytest.fixture
def pair() -> Iterator[tuple[Bus, Bus]]:
    with bus_pair(free_endpoint(), VEHICLE) as buses:
        yield buses


JPEG = tiny_jpeg()
ADJ = [Adjustment("w_lon", "III", 0.5), Adjustment("w_coll", "I", 2.0)]
MARK = 7_000_000  # marker values of the valid messages (no mutation produces them)


def scene(mark: int) -> SceneState:
    return SceneState(
        scenario="highway-v0", seed=7, episode_id="test", step=mark, sim_time_s=0.3, dt_s=0.1,
        ego=EgoState(x_m=1.0, y_m=4.0, heading_rad=0.01, speed_mps=25.0, accel_mps2=0.5,
                     yaw_rate_radps=0.01, steering_rad=0.02),
        agents=[AgentState(id=2, x_m=30.0, y_m=4.0, heading_rad=0.0, speed_mps=22.0,
                           vx_mps=22.0, vy_mps=0.5)],
        lanes=[LaneGeometry.from_points(id="0>1#1", points=[(0.0, 4.0), (100.0, 4.0)],
                            width_m=4.0, speed_limit_mps=30.0)],
        ego_lane=0, target_x_m=200.0, target_y_m=4.0, speed_min_mps=20.0, speed_max_mps=30.0,
        lane_index=1, lane_count=3,
    )


#: For each message type: its registry topic, the subscriber kind its consumers declare, a
#: factory of valid messages carrying ``mark``, and the field holding the mark.
TYPES: dict[type[msgspec.Struct], tuple[str, str, Callable[[int], msgspec.Struct], str]] = {
    SceneState: ("sim/scene", "latest", scene, "step"),  # planner, style: Latest
    Control: ("planner/control", "queue",  # sim: Queue
              lambda m: Control(step=m, accel_mps2=-1.5, steering_rad=0.02), "step"),
    PlanMessage: ("planner/plan", "callback", lambda m: PlanMessage(  # launcher, viz
        step=m, sim_time_s=0.3, candidates=[[(2.5, 0.0), (5.0, 0.1)], [(2.0, 0.0), (4.0, -0.2)]],
        costs={"c_coll": [0.0, 1.0], "C_total": [1.2, 6.3]}, selected=0,
        weights=W.base_weights(), style="conservative", cycle_latency_ms=41.5, planner="fts",
        dt_s=0.5), "step"),
    CameraFrame: ("sim/camera", "latest", lambda m: CameraFrame(  # style: Latest
        step=m, sim_time_s=0.3, jpeg=JPEG, width=16, height=12), "step"),
    WeightUpdate: ("style/weights", "queue", lambda m: WeightUpdate(  # planner: Queue
        seq=m, sim_time_s=20.0, style="conservative", adjustments=ADJ, source="style/mock"),
        "seq"),
    StyleDecision: ("style/decision", "callback", lambda m: StyleDecision(
        seq=m, sim_time_s=20.0, style="conservative", adjustments=ADJ, rationale="dense",
        backend="mock", model="mock-1", prompt_hash="ab12", latency_s=0.8,
        raw_answer='{"style": "conservative"}', question="how?", accepted=True), "seq"),
    EpisodeSummary: ("sim/episode", "callback", lambda m: EpisodeSummary(
        scenario="highway-v0", seed=m, steps=300, sim_time_s=30.0, crashed=False,
        offroad=False, deadline_misses=2, reason="time_limit"), "seed"),
    StyleStatus: ("style/status", "callback", lambda m: StyleStatus(
        sim_time_s=5.0, ticks=m, requests=3, skipped=1, abandoned=0, accepted=2, rejected=1,
        rejections={"schema": 1}, backend="mock://"), "ticks"),
    WeightsInForce: ("planner/weights", "queue", lambda m: WeightsInForce(
        weights=W.base_weights(), style="conservative", seq=m, age_s=1.5), "seq"),
    Preference: ("passenger/preference", "callback", lambda m: Preference(seq=m, text="relaxed"), "seq"),  # style
}

#: Fields whose negative value is invalid by contract (counts, indices).
NEGATIVE_INVALID: dict[type, tuple[str, ...]] = {
    EpisodeSummary: ("steps", "deadline_misses"),
    StyleStatus: ("ticks", "requests", "skipped", "abandoned", "accepted", "rejected"),
    PlanMessage: ("selected",),
    SceneState: ("lane_count", "lane_index"),
}


def builtins(msg: msgspec.Struct) -> dict[str, Any]:
    """``msg`` as msgpack-ready data: dicts, lists (tuples too), bytes kept as bytes."""
    return json_copy(msgspec.to_builtins(msg, builtin_types=(bytes,)))


def leaf_paths(value: Any, kind: type, path: tuple = ()) -> Iterator[tuple]:
    """Paths to every leaf of ``kind`` (floats: every float field, nested ones included)."""
    if isinstance(value, dict):
        for key, item in value.items():
            yield from leaf_paths(item, kind, (*path, key))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            yield from leaf_paths(item, kind, (*path, i))
    elif type(value) is kind:
        yield path


def set_path(obj: Any, path: tuple, value: Any) -> Any:
    obj = json_copy(obj)
    target = obj
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return obj


def json_copy(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: json_copy(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_copy(v) for v in obj]
    return obj


def random_msgpack_value(rng: random.Random, depth: int = 0) -> Any:
    pick = rng.randrange(10 if depth < 3 else 7)
    if pick == 0:
        return None
    if pick == 1:
        return rng.choice([True, False])
    if pick == 2:
        return rng.choice([0, -1, 1, 2**63 - 1, -(2**63), 2**64 - 1, rng.randint(-1000, 1000)])
    if pick == 3:
        return rng.choice([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, rng.uniform(-1e3, 1e3)])
    if pick == 4:
        return random_text(rng, rng.randint(0, 10))
    if pick == 5:
        return rng.randbytes(rng.randint(0, 16))
    if pick == 6:
        return rng.choice(["", "aggressive", "C_total", "w_coll"])
    if pick == 7:
        return [random_msgpack_value(rng, depth + 1) for _ in range(rng.randint(0, 4))]
    return {random_text(rng, 3): random_msgpack_value(rng, depth + 1)
            for _ in range(rng.randint(0, 4))}


class Plan:
    """What to publish on one key, and what must come of it."""

    def __init__(self) -> None:
        self.items: list[tuple[bytes, str, str]] = []  # (payload, encoding, category)
        self.marks: list[int] = []
        self.expect: collections.Counter[str] = collections.Counter()

    def add(self, payload: bytes, encoding: str, category: str) -> None:
        self.items.append((payload, encoding, category))
        self.expect[category] += 1


def build_plan(rng: random.Random, msg_type: type, n: int, huge_mb: int) -> Plan:
    """``n`` payloads for ``msg_type``: garbage of every sort, valid messages interleaved."""
    topic, _, make, mark_field = TYPES[msg_type]
    tag = busmod.encoding_tag(msg_type)
    other_tag = busmod.encoding_tag(Control if msg_type is not Control else SceneState)
    base = builtins(make(1))
    float_paths = list(leaf_paths(base, float))
    int_paths = [p for p in leaf_paths(base, int) if p != (mark_field,)]
    str_paths = list(leaf_paths(base, str))
    fields = msgspec.structs.fields(msg_type)
    required = [f.encode_name for f in fields if f.required]
    plan = Plan()
    enc = msgspec.msgpack.encode

    # Every float field, nested ones included, gets NaN, +inf and -inf: all invalid.
    for path in float_paths:
        for value in (math.nan, math.inf, -math.inf):
            plan.add(enc(set_path(base, path, value)), tag, "invalid:non_finite")
    for name in NEGATIVE_INVALID.get(msg_type, ()):
        plan.add(enc({**base, name: -1}), tag, "invalid:negative_count")
        plan.add(enc({**base, name: -(2**63)}), tag, "invalid:negative_count")
    if msg_type is StyleStatus:
        plan.add(enc({**base, "rejections": {"schema": -3}}), tag, "invalid:negative_count")
    # Big payloads: garbage of 1-8 MB under the right tag (a valid huge one is interleaved).
    plan.add(rng.randbytes(huge_mb * 2**20), tag, "garbage:huge")
    if msg_type is CameraFrame:
        plan.add(enc({**base, "jpeg": JPEG + bytes(MAX_IMAGE_BYTES)}), tag, "invalid:image_too_big")
        plan.add(enc({**base, "width": 8192}), tag, "invalid:image_too_big")
        plan.add(enc({**base, "jpeg": jpeg_claiming(JPEG, 60000, 60000)}), tag,
                 "invalid:image_too_big")
    good_payloads = [enc(make(1))]
    while len(plan.items) < n:
        if len(plan.items) % 10 == 0:  # a valid message every 10th, each with its own mark
            mark = MARK + len(plan.marks)
            msg = make(mark)
            if len(plan.marks) == 3 and msg_type is SceneState:  # well-formed but over the size cap
                plan.add(enc(msgspec.structs.replace(msg, scenario="x" * (huge_mb * 2**20))), tag,
                         "invalid:oversize")
            plan.marks.append(mark)
            plan.add(enc(msg), tag, "valid")
            continue
        pick = rng.randrange(13)
        if pick == 0:
            plan.add(rng.randbytes(rng.randint(0, 512)), tag, "garbage:random_bytes")
        elif pick == 1:
            plan.add(enc(random_msgpack_value(rng)), tag, "garbage:wrong_shape")
        elif pick == 2:  # a map of made-up keys, or the fields as an array
            if rng.random() < 0.5:
                plan.add(enc({random_text(rng, 4) + "?": 1 for _ in range(rng.randint(0, 5))}),
                         tag, "garbage:wrong_shape")
            else:
                plan.add(enc(list(base.values())), tag, "garbage:wrong_shape")
        elif pick == 3:  # the encoding tag is wrong in one of three ways
            which = rng.randrange(3)
            payload = rng.choice(good_payloads)
            if which == 0:
                plan.add(payload, rng.choice(["text/plain", "", "application/json",
                                              "application/msgpack", "zenoh/bytes"]), "tag:encoding")
            elif which == 1:
                plan.add(payload, other_tag, "tag:type")
            else:
                other = rng.choice([v for v in (0, 1, SCHEMA_VERSION + 1, 99) if v != SCHEMA_VERSION])
                plan.add(payload, tag.replace(f"/v{SCHEMA_VERSION}", f"/v{other}"), "tag:version")
        elif pick == 4 and required:  # a required field missing
            raw = dict(base)
            del raw[rng.choice(required)]
            plan.add(enc(raw), tag, "invalid:missing_field")
        elif pick == 5 and (int_paths or float_paths):  # a number replaced by a string
            path = rng.choice(int_paths + float_paths)
            plan.add(enc(set_path(base, path, rng.choice(["1", "", "nan"]))), tag, "invalid:wrong_type")
        elif pick == 6 and str_paths:  # a string replaced by a list
            plan.add(enc(set_path(base, rng.choice(str_paths), [1, 2])), tag, "invalid:wrong_type")
        elif pick == 7 and int_paths:  # any int: negative, huge, float (unknown verdict)
            path = rng.choice(int_paths)
            value = rng.choice([-1, -(2**31), 2**63 - 1, 2**64 - 1, -(2**63), 0])
            plan.add(enc(set_path(base, path, value)), tag, "maybe:int_value")
        elif pick == 8 and any(isinstance(v, list) for v in base.values()):  # wrong lengths
            lists = [p for p in leaf_paths_lists(base)]
            path = rng.choice(lists)
            target = get_path(base, path)
            if target and isinstance(target[0], (int, float)) and path_is_point(path):
                new = target + [0.0] if rng.random() < 0.5 else target[:1]  # (x, y) -> 3 or 1
                plan.add(enc(set_path(base, path, new)), tag, "invalid:wrong_length")
            else:
                new = target + target[:1] if target and rng.random() < 0.5 else []
                plan.add(enc(set_path(base, path, new)), tag, "maybe:list_length")
        elif pick == 9:  # unknown extra field: ignored by design
            plan.add(enc({**base, "zz_extra": random_msgpack_value(rng)}), tag, "maybe:extra_field")
        else:  # byte-level damage of a valid payload
            plan.add(bit_mutate(rng, rng.choice(good_payloads)), tag, "maybe:bit_flip")
    return plan


def leaf_paths_lists(value: Any, path: tuple = ()) -> Iterator[tuple]:
    if isinstance(value, dict):
        for key, item in value.items():
            yield from leaf_paths_lists(item, (*path, key))
    elif isinstance(value, list):
        yield path
        for i, item in enumerate(value):
            yield from leaf_paths_lists(item, (*path, i))


def get_path(obj: Any, path: tuple) -> Any:
    for key in path:
        obj = obj[key]
    return obj


def path_is_point(path: tuple) -> bool:
    """A (x, y) tuple: a centreline or candidate point."""
    return len(path) >= 2 and isinstance(path[-1], int) and (
        "centerline" in path or "candidates" in path)


def test_fuzz_bus_every_message_type(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    rng = random.Random(4242)
    per_type = 1_120
    hook_errors: list[Any] = []
    old_hook = threading.excepthook
    threading.excepthook = lambda args: hook_errors.append(args)  # nothing may escape a thread
    try:
        plans: dict[type, Plan] = {}
        checks: dict[type, busmod.Queue] = {}
        service_subs: dict[type, busmod.Subscription] = {}
        delivered: dict[type, list[Any]] = collections.defaultdict(list)
        for i, (msg_type, (topic, kind, _, _)) in enumerate(TYPES.items()):
            plans[msg_type] = build_plan(rng, msg_type, per_type, huge_mb=1 + i % 8)
            key = b.topic_key(topic)
            checks[msg_type] = b.queue(key, maxsize=per_type + 10, msg_type=msg_type)
            if kind == "latest":
                service_subs[msg_type] = b.latest(key, msg_type=msg_type)
            elif kind == "queue":
                service_subs[msg_type] = b.queue(key, maxsize=64, msg_type=msg_type)
            else:
                service_subs[msg_type] = b.subscribe(key, delivered[msg_type].append, msg_type=msg_type)
        probe = a.publisher(PLANNER_PLAN)
        assert wait_until(lambda: probe.matched, 10.0)
        time.sleep(0.3)  # every subscriber's declaration reached the publishing session
        # Publish everything, the types interleaved, each key in its plan's order.
        queues = {t: collections.deque(p.items) for t, p in plans.items()}
        keys = {t: a.topic_key(TYPES[t][0]) for t in plans}
        start = time.monotonic()
        while queues:
            msg_type = rng.choice(list(queues))
            payload, encoding, _ = queues[msg_type].popleft()
            a.put_raw(keys[msg_type], payload, encoding)
            if not queues[msg_type]:
                del queues[msg_type]
        sent = {t: len(p.items) for t, p in plans.items()}
        for msg_type, sub in checks.items():
            assert wait_until(lambda: sub.received == sent[msg_type], 60.0), (
                msg_type.__name__, sub.received, sent[msg_type])
        for msg_type, sub in service_subs.items():
            assert wait_until(lambda: sub.received == sent[msg_type], 30.0), msg_type.__name__
        elapsed = time.monotonic() - start
        cb_subs = [s for s in service_subs.values() if isinstance(s, busmod.CallbackSubscription)]
        assert wait_until(lambda: all(len(s) == 0 for s in cb_subs), 10.0)
        time.sleep(0.05)

        total_sent = sum(sent.values())
        kinds: collections.Counter[str] = collections.Counter()
        categories: collections.Counter[str] = collections.Counter()
        print(f"\nbus fuzz: {total_sent} payloads in {elapsed:.1f} s over zenoh loopback")
        print(f"  {'type':<15} {'sent':>5} {'valid':>5} {'accepted':>8}  dropped by kind")
        for msg_type, plan in plans.items():
            sub = checks[msg_type]
            dropped = sub.dropped
            kinds.update(dropped)
            categories.update(plan.expect)
            n_dropped = sum(dropped.values())
            print(f"  {msg_type.__name__:<15} {sent[msg_type]:>5} {len(plan.marks):>5} "
                  f"{sub.accepted:>8}  {dict(sorted(dropped.items()))}")
            # Every sample was seen and either accepted or dropped and counted, by kind.
            assert sub.received == sent[msg_type]
            assert "overflow" not in dropped and "error" not in dropped, dropped
            assert sub.accepted + n_dropped == sent[msg_type]
            assert set(dropped) <= set(busmod.DROP_KINDS)
            # Wrong tags are dropped before decoding, each under its own kind.
            assert dropped.get("encoding", 0) == plan.expect["tag:encoding"]
            assert dropped.get("type", 0) == plan.expect["tag:type"]
            assert dropped.get("version", 0) == plan.expect["tag:version"]
            # Everything known to be bad was dropped; only valid or "maybe" items got through.
            known_bad = sum(c for k, c in plan.expect.items()
                            if k.split(":")[0] in ("invalid", "garbage", "tag"))
            maybe = sum(c for k, c in plan.expect.items() if k.startswith("maybe:"))
            assert n_dropped >= known_bad
            assert len(plan.marks) <= sub.accepted <= len(plan.marks) + maybe
            # The valid messages interleaved with the garbage all arrived, in order, intact.
            accepted = sub.drain()
            mark_field = TYPES[msg_type][3]
            marks = [getattr(m, mark_field) for m in accepted
                     if MARK <= getattr(m, mark_field) < MARK + per_type]
            assert marks == plan.marks, msg_type.__name__
            for msg in accepted:
                assert type(msg) is msg_type
                payload, tag = busmod.encode(msg)  # every accepted message re-validates
                assert busmod.decode(msg_type, payload, tag) == msg
            # The subscriber kind the service declares saw the same stream.
            svc = service_subs[msg_type]
            assert svc.accepted == sub.accepted
            assert svc.received == svc.accepted + sum(svc.dropped.values()) - svc.dropped.get("overflow", 0)
            if isinstance(svc, busmod.Latest):
                assert type(svc.peek()) is msg_type  # holds the newest accepted message
            if isinstance(svc, busmod.CallbackSubscription):
                assert svc.callback_errors == 0
                assert len(delivered[msg_type]) + svc.dropped.get("overflow", 0) == svc.accepted
        report("payloads by category", dict(categories))
        report("drops by kind (all types)", dict(kinds))
        assert total_sent >= 10_000
        assert not hook_errors, hook_errors
        assert all(k in kinds for k in ("encoding", "type", "version", "malformed", "invalid", "oversize"))
    finally:
        threading.excepthook = old_hook


def test_fuzz_query_replies(pair: tuple[Bus, Bus]) -> None:
    """The queried types (planner/weights, sim/camera_latest): bad replies never escape."""
    a, b = pair
    rng = random.Random(99)
    replies: collections.deque[tuple[bytes, str, bool]] = collections.deque()
    good, tag = busmod.encode(TYPES[WeightsInForce][2](MARK))
    key = a.topic_key("planner/weights")

    def on_query(query: Any) -> None:  # raw zenoh queryable answering what the test says
        payload, encoding, _ = replies[0]
        query.reply(key, payload, encoding=encoding)

    zq = a._session.declare_queryable(key, on_query)
    try:
        time.sleep(0.3)
        base = builtins(TYPES[WeightsInForce][2](1))
        counts: collections.Counter[str] = collections.Counter()
        n = 240
        for i in range(n):
            pick = i % 6
            if pick == 0:
                item = (good, tag, True)
            elif pick == 1:
                item = (rng.randbytes(rng.randint(0, 64)), tag, False)
            elif pick == 2:
                item = (good, busmod.encoding_tag(Control), False)
            elif pick == 3:
                item = (msgspec.msgpack.encode({**base, "weights": {"w_coll": math.nan}}), tag, False)
            elif pick == 4:
                item = (msgspec.msgpack.encode({**base, "age_s": math.inf}), tag, False)
            else:
                item = (bit_mutate(rng, good), tag, None)
            replies.clear()
            replies.append(item)
            result = b.query(key, timeout_s=2.0, msg_type=WeightsInForce)  # never raises
            if item[2] is True:
                assert result == TYPES[WeightsInForce][2](MARK)
            elif item[2] is False:
                assert result is None
            counts["valid reply" if result is not None else "no valid reply"] += 1
        dropped = b.dropped().get("<query replies>", {})
        report(f"query reply fuzz: {n} queries", {**counts, **{f"dropped:{k}": v for k, v in dropped.items()}})
        assert counts["valid reply"] >= n // 6
        assert sum(dropped.values()) == counts["no valid reply"]
    finally:
        zq.undeclare()
