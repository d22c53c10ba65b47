"""The style stream and the planner's style gate, as pure logic."""

import threading
import time

import pytest

from services.common import weights as W
from services.common.weights import Adjustment
from services.common.contract.style import WeightUpdate
from services.planner.style_gate import StyleGate
from services.style.backends import BackendAnswer, BackendError
from services.style.stream import StyleStream
from tests.test_sim_adapter import HighwaySim  # noqa: F401  (highway-env import order)

GOOD = '{"style": "conservative", "adjustments": [{"weight": "w_lon", "level": "I", "factor": 2.0}], "rationale": "busy"}'


class FakeBackend:
    name = "fake"

    def __init__(self, text=GOOD, delay_s=0.0, error=None):
        self.text, self.delay_s, self.error = text, delay_s, error
        self.calls = 0
        self.in_flight = 0
        self.max_in_flight = 0
        self._lock = threading.Lock()

    def ask(self, image_jpeg, messages, schema, timeout_s):
        with self._lock:
            self.calls += 1
            self.in_flight += 1
            self.max_in_flight = max(self.max_in_flight, self.in_flight)
        try:
            time.sleep(self.delay_s)
            if self.error:
                raise self.error
            return BackendAnswer(self.text, self.delay_s, 10, 5, "fake-model", "fake")
        finally:
            with self._lock:
                self.in_flight -= 1

    def close(self):
        pass


@pytest.fixture(scope="module")
def scene():
    sim = HighwaySim("highway-4-2.0", seed=1000, render=True)
    s = sim.reset()
    jpeg = sim.camera_jpeg()
    sim.close()
    return s, jpeg


def wait_result(stream, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        out = stream.poll()
        if out is not None:
            return out
        time.sleep(0.01)
    raise AssertionError("no result")


def test_accepted_answer_becomes_a_weight_update(scene):
    s, jpeg = scene
    stream = StyleStream(FakeBackend(), "fake://", shots=0)
    assert stream.due(0.0) and stream.tick(0.0, s, jpeg)
    decision, update = wait_result(stream)
    assert decision.accepted and decision.style == "conservative" and decision.prompt_hash
    assert update.adjustments == [Adjustment("w_lon", "I", 2.0)] and update.seq == 1
    assert not stream.due(4.9) and stream.due(5.0)


def test_rejected_answer_publishes_the_reason_and_no_update(scene):
    s, jpeg = scene
    bad = GOOD.replace('"factor": 2.0', '"factor": 9.0')
    stream = StyleStream(FakeBackend(text=bad), "fake://", shots=0)
    stream.tick(0.0, s, jpeg)
    decision, update = wait_result(stream)
    assert update is None and not decision.accepted
    assert decision.rejection_reason.startswith("out_of_range")
    assert stream.rejections == {"out_of_range": 1}


def test_slow_backend_ticks_are_skipped_never_overlapped(scene):
    s, jpeg = scene
    backend = FakeBackend(delay_s=0.5)
    stream = StyleStream(backend, "fake://", period_s=0.1, timeout_s=5.0, shots=0)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.2:
        now = time.monotonic() - t0
        if stream.due(now):
            stream.tick(now, s, jpeg)
        stream.poll()
        time.sleep(0.01)
    assert backend.max_in_flight == 1
    assert stream.skipped >= 5 and stream.requests <= 3


def test_hanging_backend_is_abandoned_after_the_timeout(scene):
    s, jpeg = scene
    stream = StyleStream(FakeBackend(delay_s=3.0), "fake://", timeout_s=0.2, shots=0)
    stream.tick(0.0, s, jpeg)
    decision, update = wait_result(stream, timeout=3.0)
    assert update is None and decision.rejection_reason.startswith("timeout")
    assert stream.abandoned == 1 and stream.request is None


def test_backend_error_is_a_counted_rejection(scene):
    s, jpeg = scene
    stream = StyleStream(FakeBackend(error=BackendError("http", "HTTP 500")), "fake://", shots=0)
    stream.tick(0.0, s, jpeg)
    decision, _ = wait_result(stream)
    assert decision.rejection_reason == "http: HTTP 500" and stream.rejections == {"http": 1}


def update(seq, style="conservative", adjustments=(Adjustment("w_lon", "I", 2.0),), t=0.0):
    return WeightUpdate(seq=seq, sim_time_s=t, style=style, adjustments=list(adjustments), source="test")


def test_gate_applies_reset_then_adjust_and_expires_after_ttl():
    gate = StyleGate(ttl_s=15.0)
    assert gate.apply(update(1), now_s=1.0) is None
    assert gate.weights["w_lon"] == 9.0 and gate.style == "conservative"
    gate.apply(update(2, "aggressive", [Adjustment("w_speed", "I", 2.0)]), now_s=6.0)
    assert gate.weights["w_lon"] == W.BASE_WEIGHTS["w_lon"]  # reset, not accumulated
    assert gate.weights["w_speed"] == 5.0
    gate.tick(20.9)
    assert gate.style == "aggressive"
    gate.tick(21.1)
    assert gate.weights == W.BASE_WEIGHTS and gate.style is None and gate.expired == 1


def test_gate_revalidates_and_rejects_whole_updates():
    gate = StyleGate()
    gate.apply(update(1), 0.0)
    before = dict(gate.weights)
    # bypass WeightUpdate's own checks: the gate must not trust the sender
    import msgspec
    bad = msgspec.structs.replace(update(2), adjustments=[Adjustment("w_lon", "I", 2.0), Adjustment("w_coll", "III", 0.5)])
    assert "w_coll" in gate.apply(bad, 1.0)
    assert gate.weights == before and gate.seq == 1


def test_gate_leaves_new_episodes_to_its_owner():
    """Sim time going back is no new episode for the gate; the planner's EpisodeTracker tells
    one and resets the gate (tests/test_episodes.py)."""
    gate = StyleGate()
    gate.apply(update(1), 10.0)
    gate.tick(0.0)
    assert gate.seq == 1 and gate.weights != W.BASE_WEIGHTS
    gate.reset()
    assert gate.weights == W.BASE_WEIGHTS and gate.seq == -1 and gate.last_seq == 1


def test_the_stream_aborts_the_request_it_abandons(scene):
    """A request past its timeout is abandoned and the backend told to cut it off (its
    connection closed), not left hanging in its thread."""

    class Hanging(FakeBackend):
        def __init__(self):
            super().__init__()
            self.aborted = threading.Event()

        def ask(self, image_jpeg, messages, schema, timeout_s):
            self.aborted.wait(30.0)
            raise BackendError("timeout", "cut off")

        def abort(self):
            self.aborted.set()

    backend = Hanging()
    stream = StyleStream(backend, "hanging://", timeout_s=0.2, shots=0)
    assert stream.tick(0.0, scene[0], scene[1])
    decision, update = wait_result(stream)
    assert decision.rejection_reason.startswith("timeout") and update is None
    assert backend.aborted.wait(1.0), "the abandoned request was not aborted"
    assert stream.abandoned == 1


def test_the_prompt_is_rendered_off_the_callers_loop(scene):
    """tick() returns at once even when rendering the prompt is slow; a template that fails
    becomes a 'prompt' rejection, not an exception on the service's loop."""
    from services.style.prompting import PromptBuilder, PromptTemplateError

    release, rendered = threading.Event(), threading.Event()

    class SlowTemplates(PromptBuilder):
        def build(self, facts, examples=(), **drive):
            release.wait(10.0)  # rendering stays blocked until the caller has its tick back
            rendered.set()
            return super().build(facts, examples)

    class BrokenTemplates(PromptBuilder):
        def build(self, facts, examples=(), **drive):
            raise PromptTemplateError("question.md.j2", 3, "sandbox violation: too big")

    stream = StyleStream(FakeBackend(), "fake://", shots=0, templates=SlowTemplates())
    try:
        assert stream.tick(0.0, scene[0], scene[1])
        assert not rendered.is_set()  # tick() came back while the prompt was still being rendered
    finally:
        release.set()
    decision, update = wait_result(stream)
    assert decision.accepted and decision.prompt_hash and decision.question

    stream = StyleStream(FakeBackend(), "fake://", shots=0, templates=BrokenTemplates())
    assert stream.tick(0.0, scene[0], scene[1])
    decision, update = wait_result(stream)
    assert not decision.accepted and update is None
    assert decision.rejection_reason.startswith("prompt: ") and "sandbox violation" in decision.rejection_reason


def test_gate_rejects_replayed_and_out_of_order_updates():
    """A replay never renews the TTL; an older update never replaces a newer one; after the
    TTL (or a new episode) a restarted style service's seq 1 is accepted again."""
    gate = StyleGate(ttl_s=15.0)
    assert gate.apply(update(5), now_s=0.0) is None
    assert "replayed or out of order" in gate.apply(update(5), now_s=10.0)  # replay
    gate.tick(15.5)  # the replay did not renew the TTL: expired 15 s after seq 5
    assert gate.weights == W.BASE_WEIGHTS and gate.expired == 1
    assert gate.apply(update(1), now_s=16.0) is None  # back on base: any seq again
    assert gate.apply(update(3, "aggressive", [Adjustment("w_speed", "I", 2.0)]), now_s=17.0) is None
    assert gate.apply(update(2), now_s=18.0) is not None  # out of order
    assert gate.style == "aggressive" and gate.seq == 3
    assert gate.rejected == {"stale_seq": 2}


def test_gate_rejection_counter_keys_are_bounded_and_logging_throttled(caplog):
    import types

    import msgspec

    from services.planner.style_gate import REJECTION_CODES

    gate = StyleGate()
    with caplog.at_level("WARNING", logger="services.planner.style_gate"):
        for i in range(500):  # 500 different out-of-range factors, each its own reason text
            bad = msgspec.structs.replace(update(i + 1), adjustments=[Adjustment("w_lon", "I", 3.0 + (i + 1) / 1000)])
            assert "outside level I" in gate.apply(bad, float(i))
        gate.apply(types.SimpleNamespace(seq=1000, style="sporty", adjustments=[]), 600.0)  # a duck: no checks
    assert gate.rejected == {"out_of_range": 500, "unknown_style": 1}
    assert set(gate.rejected) <= set(REJECTION_CODES)
    logged = [r for r in caplog.records if "rejected" in r.getMessage()]
    assert len(logged) == 2, [r.getMessage() for r in logged]  # once per code, not 501 lines
