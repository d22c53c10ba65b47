"""The offline backends: ``mock://`` (deterministic, answers from the image or the scene
facts, with injectable faults) and ``oracle://`` (the few-shot labelling rule)."""

from __future__ import annotations

import json
import logging
import random
import threading
import time
from collections.abc import Callable
from typing import Any

from services.common import weights
from services.style import judges
from services.style.backends.base import BackendAnswer, BackendError, _check_request
from services.style.backends.frames import analyse_frame, mock_decision
from services.style.facts import SceneFacts
from services.style.labelling import LABEL_RULE_VERSION

log = logging.getLogger(__name__)


_MOCK_KEYS = ("latency_s", "malformed", "unknown_weight", "out_of_range", "hang", "seed",
              "px_per_m", "style", "wrong", "adversarial")
_FAULT_KINDS = ("hang", "malformed", "unknown_weight", "out_of_range")


class MockBackend:
    """Deterministic backend answering from the image itself, with injectable faults.

    Per request the seeded RNG draws one uniform number per fault kind (always all four, so a
    run's sequence does not depend on which faults fire); the first firing fault in the order
    hang, malformed, unknown_weight, out_of_range wins. ``latency_s`` is slept before
    answering; a latency or hang reaching ``timeout_s`` sleeps ``timeout_s`` and raises a
    ``timeout`` :class:`BackendError`, as a real server would.

    Hallucination, a valid answer calling for the wrong style: ``wrong`` is the share of answers
    that call for the opposite of the rule's style (drawn from an RNG of their own, so the fault
    draws above stay the same); ``adversarial`` answers every time with the opposite. Neither
    combines with a forced ``style``.
    """

    name = "mock"
    #: Given the scene facts the prompt states (``ask(..., facts=)``), it judges from them.
    reads_facts = True

    def __init__(
        self,
        latency_s: float = 0.0,
        malformed: float = 0.0,
        unknown_weight: float = 0.0,
        out_of_range: float = 0.0,
        hang: float = 0.0,
        seed: int = 0,
        px_per_m: float | None = None,
        sleep: Callable[[float], None] = time.sleep,
        style: str | None = None,
        wrong: float = 0.0,
        adversarial: bool = False,
    ) -> None:
        if style is not None:
            judges.extreme_answer(style)  # unknown: ValueError naming the valid ones
            if wrong or adversarial:
                raise ValueError("a forced style cannot be wrong: give style, or wrong / adversarial")
        if not 0.0 <= wrong <= 1.0:
            raise ValueError(f"wrong must be a share in [0, 1], got {wrong!r}")
        self.style = style
        self.wrong = 1.0 if adversarial else wrong
        self._wrong_rng = random.Random(f"wrong-{seed}")
        self.latency_s = latency_s
        self.probabilities = {
            "hang": hang, "malformed": malformed,
            "unknown_weight": unknown_weight, "out_of_range": out_of_range,
        }
        self.seed = seed
        self.px_per_m = px_per_m
        self.model = "mock-rules-v1"
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._sleep = sleep

    def close(self) -> None:
        """Nothing to release."""

    def _draw(self) -> tuple[str | None, random.Random]:
        with self._lock:
            draws = {kind: self._rng.random() for kind in _FAULT_KINDS}
            sub = random.Random(self._rng.getrandbits(64))
        for kind in _FAULT_KINDS:
            if draws[kind] < self.probabilities[kind]:
                return kind, sub
        return None, sub

    def ask(self, image_jpeg: bytes, messages: list[dict], schema: dict,
            timeout_s: float, facts: SceneFacts | None = None, in_force: str | None = None,
            preference: str | None = None) -> BackendAnswer:
        """See :meth:`Backend.ask`; the messages and schema are checked but not read. The answer:
        the fixed extreme update with ``style``; else, given ``facts`` and an ego found in the frame,
        the driver rule (``judges.driver_judgement``, with its hysteresis around the style
        ``in_force`` and the passenger's ``preference``); else the frame rule (:func:`mock_decision`)."""
        _check_request(image_jpeg, messages, timeout_s)
        t0 = time.perf_counter()
        fault, rng = self._draw()
        if fault == "hang" or self.latency_s >= timeout_s:
            log.debug("mock: %s, sleeping the whole timeout", fault or "latency")
            self._sleep(timeout_s)
            raise BackendError("timeout", f"mock backend gave no answer within {timeout_s:g} s")
        if self.latency_s > 0:
            self._sleep(self.latency_s)
        if self.style is not None:
            answer = judges.extreme_answer(self.style)
        else:
            with self._lock:
                wrong = self._wrong_rng.random() < self.wrong
            frame = analyse_frame(image_jpeg, self.px_per_m)
            if facts is not None and frame.ego_found:
                answer = judges.driver_judgement(facts, opposite=wrong, in_force=in_force, preference=preference)
            else:
                answer = mock_decision(frame)
                answer = judges.opposite_answer(answer) if wrong else answer
            if wrong:
                log.debug("mock: answering with the wrong style (%s)", answer["style"])
        if fault == "malformed":
            text = self._malformed(answer, rng)
        else:
            if fault == "unknown_weight":
                answer["adjustments"][0]["weight"] = rng.choice(
                    ["w_comfort", "w_jerk", "w_fun", "W_COLL", "speed"]
                )
            elif fault == "out_of_range":
                adj = answer["adjustments"][0]
                low, high = weights.LEVEL_RANGES[adj["level"]]
                adj["factor"] = round(
                    rng.choice([low - rng.uniform(0.01, low / 2), high + rng.uniform(0.1, 2.0)]), 3
                )
            text = json.dumps(answer)
        if fault:
            log.debug("mock: injected fault %s", fault)
        return BackendAnswer(
            text=text,
            latency_s=time.perf_counter() - t0,
            prompt_tokens=None,
            completion_tokens=None,
            model=self.model,
            backend=self.name,
        )

    @staticmethod
    def _malformed(answer: dict[str, Any], rng: random.Random) -> str:
        good = json.dumps(answer)
        variant = rng.randrange(3)
        if variant == 0:  # truncated mid-object
            return good[: rng.randrange(1, len(good) - 1)]
        if variant == 1:  # prose, no JSON at all
            return "I would drive " + answer["style"] + " here because " + answer["rationale"]
        return good.replace('"', "'")  # Python-style quotes: not JSON


class OracleBackend:
    """The few-shot labelling rule applied to the live scene facts (``judges.oracle_answer``): the
    answer of a VLM that had learned the few-shot examples perfectly, as an upper bound."""

    name = "oracle"
    reads_facts = True
    model = f"labelling-rule-v{LABEL_RULE_VERSION}"

    def close(self) -> None:
        """Nothing to release."""

    def ask(self, image_jpeg: bytes, messages: list[dict], schema: dict,
            timeout_s: float, facts: SceneFacts | None = None, in_force: str | None = None,
            preference: str | None = None) -> BackendAnswer:
        """See :meth:`Backend.ask`; answers from ``facts`` (required, with the hysteresis around the
        style ``in_force`` and the passenger's ``preference``), the image is checked only."""
        _check_request(image_jpeg, messages, timeout_s)
        if facts is None:
            raise BackendError("facts", "oracle:// answers from the scene facts, and none were given")
        t0 = time.perf_counter()
        text = json.dumps(judges.oracle_answer(facts, in_force, preference))
        return BackendAnswer(text=text, latency_s=time.perf_counter() - t0, prompt_tokens=None,
                             completion_tokens=None, model=self.model, backend=self.name)
