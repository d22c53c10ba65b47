"""The style stream: every period, ask the VLM backend once, turn the answer into a decision.

Pure logic (no bus): the service feeds it the clock, the latest scene and camera frame, and
publishes what :meth:`StyleStream.poll` returns. The backend request runs in a worker
thread, so the caller never waits on the VLM; a tick that finds a request in flight is
skipped and counted (requests never overlap); a request past its timeout is abandoned (its
late answer, if any, is discarded; an HTTP backend's connection is cut) and counted. The
prompt is rendered in that worker thread as well (bounded in size and time by
:mod:`services.style.prompting`), so a slow template never holds up the service's loop; a
template that fails is a ``prompt`` rejection.

A steady judgement: the style in force (that of the last update sent) goes to the backend with
every request, in the prompt (``style_in_force``) and to a backend that judges from the facts, so a
judge can keep it unless the scene calls for the other one. An accepted answer calling for the
bolder style (:data:`BOLDER`) than the one in force is held back (a decision with ``held``, no
update) until ``switch_after`` answers in a row call for it; the update in force stays until then.
A driver does not take to pushing on one look: the judgement feeds back into the scene (an
aggressive car closes on its leader), and taken at once it makes a cycle of switches. Caution
waits for no second answer: a queue or a car closing in does not wait for the next look.

A style also stays in force for at least ``min_dwell_s`` of sim time (:data:`DEFAULT_MIN_DWELL_S`)
before an answer may switch away from it: each style drives the scene towards the other one's
reading (an aggressive car closes to a gap the judge finds short, a conservative one opens a gap
that looks free), so without a dwell the stream cycles between them with the period of that
feedback. Only an urgent call for caution (:func:`strength` of the answer at least
:data:`URGENT_AT`: its level-I factors in the upper half of their range) cuts the dwell short.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
from pathlib import Path

from services.common import weights
from services.common.contract.scene import SceneState
from services.common.contract.style import StyleDecision, StyleStatus, WeightUpdate, check_preference_text
from services.style.answer import Decision, Rejection, answer_schema, parse_answer
from services.style.backends import Backend, BackendError, redact_url
from services.style.facts import facts_from_scene
from services.style.fewshot import Example, load_examples, select_examples
from services.style.prompting import PromptBuilder, PromptTemplateError

log = logging.getLogger(__name__)

DEFAULT_PERIOD_S = 5.0
DEFAULT_TIMEOUT_S = 10.0
DEFAULT_SHOTS = 3
#: Answers in a row that must call for the bolder style before the stream switches to it.
DEFAULT_SWITCH_AFTER = 2
#: The style a switch to which waits for ``switch_after`` answers in a row; a switch to any other
#: (the conservative style) needs no second answer (the dwell still applies to it).
BOLDER = "aggressive"
#: Sim seconds a style stays in force before an answer may switch away from it (three periods) ...
DEFAULT_MIN_DWELL_S = 15.0
#: ... unless the answer calls for caution at least this strongly (:func:`strength`).
URGENT_AT = 0.5
DEFAULT_EXAMPLES = Path(__file__).resolve().parents[2] / "fewshot_dataset" / "curated"


def check_steadiness(switch_after: int = DEFAULT_SWITCH_AFTER, min_dwell_s: float = DEFAULT_MIN_DWELL_S) -> None:
    """Refuse (ValueError) a ``switch_after`` that is not a whole number >= 1 or a ``min_dwell_s``
    that is not a finite number >= 0."""
    if isinstance(switch_after, bool) or not isinstance(switch_after, int) or switch_after < 1:
        raise ValueError(f"switch_after must be a whole number >= 1, got {switch_after!r}")
    if isinstance(min_dwell_s, bool) or not isinstance(min_dwell_s, (int, float)) \
            or not 0.0 <= min_dwell_s < float("inf"):
        raise ValueError(f"min_dwell_s must be a finite number >= 0, got {min_dwell_s!r}")


def steadiness(switch_after: int | None = None, min_dwell_s: float | None = None) -> dict:
    """The steadiness options given (None: the stream's default) as :class:`StyleStream` keywords,
    checked by :func:`check_steadiness` (ValueError)."""
    given = {name: value for name, value in (("switch_after", switch_after), ("min_dwell_s", min_dwell_s))
             if value is not None}
    check_steadiness(**given)
    return given


@dataclasses.dataclass
class _Request:
    seq: int
    sim_time_s: float
    started_wall: float
    question: str
    prompt_hash: str
    thread: threading.Thread
    result: object = None  # BackendAnswer | BackendError | Exception, set by the worker
    done: threading.Event = dataclasses.field(default_factory=threading.Event)


class StyleStream:
    def __init__(
        self,
        backend: Backend,
        backend_url: str,
        period_s: float = DEFAULT_PERIOD_S,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        shots: int = DEFAULT_SHOTS,
        examples: list[Example] | None = None,
        templates: PromptBuilder | None = None,
        switch_after: int = DEFAULT_SWITCH_AFTER,
        min_dwell_s: float = DEFAULT_MIN_DWELL_S,
    ) -> None:
        if period_s <= 0 or timeout_s <= 0 or shots < 0:
            raise ValueError("period_s and timeout_s must be positive, shots >= 0")
        check_steadiness(switch_after, min_dwell_s)
        self.backend = backend
        self.backend_url = redact_url(backend_url)  # published on the bus: never a credential
        self.period_s = period_s
        self.timeout_s = timeout_s
        self.shots = shots
        self.examples = examples or []
        self.prompts = templates or PromptBuilder()
        self.schema = answer_schema()
        self.next_tick_s: float | None = None
        self.seq = 0
        self.update_seq = 0
        self.request: _Request | None = None
        self.ticks = self.requests = self.skipped = self.abandoned = 0
        self.accepted = self.rejected = 0
        self.rejections: collections.Counter[str] = collections.Counter()
        self.switch_after = switch_after
        self.min_dwell_s = float(min_dwell_s)
        self.in_force: str | None = None  # the style of the last update sent, this episode
        self.in_force_since_s: float | None = None  # sim time of the update that took it
        self._calls_for_switch = 0  # accepted answers in a row calling for another style
        self.held = self.switches = 0
        #: The passenger's preference (``services.style.preference``), None without one.
        self.preference: str | None = None

    def set_preference(self, text: str | None) -> None:
        """The passenger's preference from the next request on (checked; "" or None clears it)."""
        self.preference = None if text is None else check_preference_text(text) or None
        if self.preference:
            log.info("passenger preference: %r", self.preference)
        else:
            log.debug("no passenger preference")

    # -------------------------------------------------------------------- clock
    def reset_clock(self) -> None:
        """A new episode: tick again at its start, with no style in force."""
        self.next_tick_s = None
        self.in_force = self.in_force_since_s = None
        self._calls_for_switch = 0

    def due(self, now_s: float) -> bool:
        if self.next_tick_s is None or now_s + 1e-9 < self.next_tick_s - self.period_s:
            self.next_tick_s = now_s  # first tick, or the clock restarted
        return now_s + 1e-9 >= self.next_tick_s

    def tick(self, now_s: float, scene: SceneState, jpeg: bytes | None) -> bool:
        """Called when :meth:`due`; starts a request unless one is in flight. True if started."""
        self.ticks += 1
        while self.next_tick_s is not None and self.next_tick_s <= now_s + 1e-9:
            self.next_tick_s += self.period_s
        if self.request is not None:
            self.skipped += 1
            log.info("tick at %.1f s skipped: request %d still in flight", now_s, self.request.seq)
            return False
        if jpeg is None:
            self.skipped += 1
            log.warning("tick at %.1f s skipped: no camera frame yet", now_s)
            return False
        self.seq += 1
        request = _Request(
            seq=self.seq,
            sim_time_s=now_s,
            started_wall=time.monotonic(),
            question="",
            prompt_hash="",
            thread=None,  # type: ignore[arg-type]
        )
        in_force, preference = self.in_force, self.preference

        def work() -> None:  # the prompt is rendered here too: never on the caller's loop
            try:
                facts = facts_from_scene(scene)
                shots = select_examples(self.examples, facts, self.shots) if self.shots and self.examples else []
                prompt = self.prompts.build(facts, shots, style_in_force=in_force, preference=preference)
                request.question = prompt.messages[-1]["content"]
                request.prompt_hash = prompt.prompt_hash
                # a backend that judges from the facts themselves (mock, oracle) gets them as data;
                # a VLM reads them in the prompt
                extra = ({"facts": facts, "in_force": in_force, "preference": preference}
                         if getattr(self.backend, "reads_facts", False) else {})
                request.result = self.backend.ask(jpeg, prompt.messages, self.schema, self.timeout_s, **extra)
            except PromptTemplateError as err:
                log.error("style prompt failed: %s", err)
                request.result = BackendError("prompt", str(err))
            except BackendError as err:
                request.result = err
            except Exception as err:  # a backend bug must not kill the service
                log.exception("backend %s failed", self.backend_url)
                request.result = err
            request.done.set()

        request.thread = threading.Thread(target=work, name=f"style-request-{self.seq}", daemon=True)
        self.request = request
        self.requests += 1
        request.thread.start()
        return True

    # -------------------------------------------------------------------- results
    def poll(self) -> tuple[StyleDecision, WeightUpdate | None] | None:
        """A finished (or abandoned) request's decision and, if accepted, its weight update."""
        request = self.request
        if request is None:
            return None
        elapsed = time.monotonic() - request.started_wall
        if not request.done.is_set():
            if elapsed <= self.timeout_s + 0.5:
                return None
            self.request = None
            self.abandoned += 1
            abort = getattr(self.backend, "abort", None)  # HTTP backends: close its connection
            if abort is not None:
                try:
                    abort()
                except Exception:  # noqa: BLE001 - abandoning must not fail
                    log.exception("backend %s: abort failed", self.backend_url)
            return self._reject(request, "timeout", f"abandoned after {elapsed:.1f} s", "", elapsed), None
        self.request = None
        result = request.result
        if isinstance(result, BackendError):
            if result.code == "timeout":
                self.abandoned += 1
            return self._reject(request, result.code, result.reason, "", elapsed), None
        if isinstance(result, Exception):
            return self._reject(request, "backend", str(result), "", elapsed), None
        parsed = parse_answer(result.text)
        if isinstance(parsed, Rejection):
            return self._reject(request, parsed.code, parsed.reason, result.text, result.latency_s, result.model), None
        return self._accept(request, parsed, result.text, result.latency_s, result.model)

    def _reject(
        self, request: _Request, code: str, reason: str, raw: str, latency_s: float, model: str = ""
    ) -> StyleDecision:
        self.rejected += 1
        self.rejections[code] += 1
        log.warning("style answer %d rejected (%s): %s", request.seq, code, reason)
        return self._message(
            request, raw, latency_s, model, style="", adjustments=[], rationale="",
            accepted=False, rejection_reason=f"{code}: {reason}",
        )

    def _message(self, request: _Request, raw: str, latency_s: float, model: str, **verdict) -> StyleDecision:
        """The decision message of ``request``; ``verdict`` holds the answer-dependent fields."""
        return StyleDecision(
            seq=request.seq,
            sim_time_s=request.sim_time_s,
            backend=self.backend_url,
            model=model,
            prompt_hash=request.prompt_hash,
            latency_s=max(latency_s, 0.0),
            raw_answer=raw[:4000],
            question=request.question,
            **verdict,
        )

    def _accept(
        self, request: _Request, decision: Decision, raw: str, latency_s: float, model: str
    ) -> tuple[StyleDecision, WeightUpdate | None]:
        self.accepted += 1
        switch = self.in_force is not None and decision.style != self.in_force
        self._calls_for_switch = self._calls_for_switch + 1 if switch else 0
        why = self._hold(decision, request.sim_time_s) if switch else ""
        message = self._message(
            request, raw, latency_s, model, style=decision.style,
            adjustments=list(decision.adjustments), rationale=decision.rationale, accepted=True,
            held=bool(why),
        )
        if why:
            self.held += 1
            log.info("style answer %d (%s) held: %s", request.seq, decision.style, why)
            return message, None
        if switch:
            self.switches += 1
            self._calls_for_switch = 0
        if decision.style != self.in_force:  # a switch, or the episode's first style
            self.in_force_since_s = request.sim_time_s
        self.in_force = decision.style
        self.update_seq += 1
        update = WeightUpdate(
            seq=self.update_seq,
            sim_time_s=request.sim_time_s,
            style=decision.style,
            adjustments=list(decision.adjustments),
            source=f"style/{self.backend.name}",
        )
        return message, update

    def _hold(self, decision: Decision, now_s: float) -> str:
        """Why an accepted answer calling for a switch is held ("" if it switches)."""
        if decision.style == BOLDER and self._calls_for_switch < self.switch_after:
            return (f"{self._calls_for_switch} of {self.switch_after} answers in a row "
                    f"to switch from {self.in_force}")
        in_force_s = now_s - self.in_force_since_s  # set with the style in force
        urgent = decision.style != BOLDER and strength(decision) >= URGENT_AT
        if in_force_s + 1e-9 < self.min_dwell_s and not urgent:
            return f"{self.in_force} in force for {in_force_s:.1f} of {self.min_dwell_s:.1f} s"
        return ""

    def status(self, now_s: float) -> StyleStatus:
        return StyleStatus(
            sim_time_s=now_s,
            ticks=self.ticks,
            requests=self.requests,
            skipped=self.skipped,
            abandoned=self.abandoned,
            accepted=self.accepted,
            rejected=self.rejected,
            rejections=dict(self.rejections),
            backend=self.backend_url,
            held=self.held,
            switches=self.switches,
            preference=self.preference or "",
        )


def strength(decision: Decision) -> float:
    """How strongly an answer pushes its style, 0..1: the highest of its level-I factors as a share
    of the level's range (0 without a level-I adjustment). The judges grow these factors with their
    sureness; a VLM's answer says it the same way. An accepted answer's factors lie inside their
    level's range (``parse_answer``), so the share does too."""
    low, high = weights.LEVEL_RANGES["I"]
    return max(((a.factor - low) / (high - low) for a in decision.adjustments if a.level == "I"), default=0.0)


def load_default_examples(directory: Path | str | None) -> list[Example]:
    path = Path(directory) if directory else DEFAULT_EXAMPLES
    if directory is None and not path.is_dir():
        log.warning("no few-shot examples at %s: asking zero-shot", path)
        return []
    return load_examples(path)
