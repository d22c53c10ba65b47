"""A steady judgement: the judges keep the style in force unless the risk clears the threshold by
the hysteresis, and the stream switches only when ``switch_after`` answers in a row call for it."""

from __future__ import annotations

import json
import random

import pytest

from services.style import judges, labelling
from services.style.backends import BackendAnswer
from services.style.prompting import PromptBuilder
from services.style.stream import StyleStream
from tests.test_style_hallucination import _random_facts
from tests.test_style_stream import scene, wait_result  # noqa: F401  (fixture)

STYLES = (None, "aggressive", "conservative")


def test_both_judges_keep_the_style_in_force_inside_the_hysteresis_band():
    rng, seen = random.Random(3), set()
    for _ in range(600):
        f = _random_facts(rng)
        mock_risk, oracle_risk = judges.driver_risk(f)[0], labelling.risk_terms(f).risk
        for in_force in STYLES:
            at = 0.5 + {None: 0.0, "aggressive": judges.HYSTERESIS, "conservative": -judges.HYSTERESIS}[in_force]
            mock = judges.driver_judgement(f, in_force=in_force)["style"]
            oracle = judges.oracle_answer(f, in_force)["style"]
            assert mock == ("conservative" if mock_risk >= at else "aggressive"), (f, in_force)
            assert oracle == ("conservative" if oracle_risk >= at else "aggressive"), (f, in_force)
            if in_force and abs(mock_risk - 0.5) < judges.HYSTERESIS:
                assert mock == in_force
                seen.add(in_force)
    assert seen == {"aggressive", "conservative"}  # the band was exercised both ways
    # without a style in force the oracle is the labelling rule of the few-shot examples
    f = _random_facts(rng)
    assert judges.oracle_answer(f) == labelling.label(f)


class Scripted:
    """Answers with the next style of a script and records the style in force it was told."""

    name = "scripted"
    reads_facts = True

    def __init__(self, styles: str) -> None:
        self.styles = iter(styles)
        self.told: list[str | None] = []

    def ask(self, image_jpeg, messages, schema, timeout_s, facts=None, in_force=None):
        self.told.append(in_force)
        style = {"a": "aggressive", "c": "conservative"}[next(self.styles)]
        answer = judges.extreme_answer(style)
        return BackendAnswer(json.dumps(answer), 0.0, None, None, "scripted", "scripted")

    def close(self) -> None:
        pass


def _run(scene, script: str, switch_after: int):
    s, jpeg = scene
    backend = Scripted(script)
    stream = StyleStream(backend, "scripted://", shots=0, switch_after=switch_after)
    out = []
    for k in range(len(script)):
        assert stream.tick(5.0 * k, s, jpeg)
        decision, update = wait_result(stream)
        assert decision.accepted
        out.append((decision.style[0], decision.held, None if update is None else update.style[0]))
    return stream, backend, out


def test_a_switch_waits_for_answers_in_a_row_and_the_backend_is_told_the_style_in_force(scene):
    stream, backend, out = _run(scene, "acaccca", switch_after=2)
    assert out == [("a", False, "a"), ("c", True, None), ("a", False, "a"), ("c", True, None),
                   ("c", False, "c"), ("c", False, "c"), ("a", True, None)]
    assert backend.told == [None, "aggressive", "aggressive", "aggressive", "aggressive",
                            "conservative", "conservative"]
    assert (stream.held, stream.switches) == (3, 1)
    status = stream.status(30.0)
    assert (status.held, status.switches) == (3, 1)
    stream.reset_clock()  # a new episode starts with no style in force
    assert stream.in_force is None


def test_switch_after_one_takes_every_answer(scene):
    stream, _, out = _run(scene, "acac", switch_after=1)
    assert [u for _, _, u in out] == ["a", "c", "a", "c"] and stream.switches == 3 and stream.held == 0


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_switch_after_must_be_a_whole_number_from_one(bad):
    with pytest.raises(ValueError, match="switch_after"):
        StyleStream(Scripted(""), "scripted://", switch_after=bad)


def test_the_style_in_force_reaches_the_rendered_prompt():
    f = _random_facts(random.Random(1))
    builder = PromptBuilder()
    told = builder.build(f, style_in_force="aggressive").messages[-1]["content"]
    assert "style in force: aggressive" in told
    assert "style in force" not in builder.build(f).messages[-1]["content"]
