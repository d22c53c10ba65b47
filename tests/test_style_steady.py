"""A steady judgement: the judges keep the style in force unless the risk clears the threshold by
the hysteresis, and the stream switches only when ``switch_after`` answers in a row call for it."""

from __future__ import annotations

import json
import random

import pytest

from services.style import judges, labelling
from services.style.backends import BackendAnswer
from services.style.prompting import PromptBuilder
from services.style.answer import parse_answer
from services.style.stream import StyleStream, strength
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
    """Answers with the next style of a script and records the style in force it was told: ``a`` and
    ``c`` the extreme answers, ``m`` a mild call for caution (its factors low in level I)."""

    name = "scripted"
    reads_facts = True

    def __init__(self, styles: str) -> None:
        self.styles = iter(styles)
        self.told: list[str | None] = []
        self.preferences: list[str | None] = []

    def ask(self, image_jpeg, messages, schema, timeout_s, facts=None, in_force=None, preference=None):
        self.told.append(in_force)
        self.preferences.append(preference)
        letter = next(self.styles)
        answer = judges.extreme_answer({"a": "aggressive", "c": "conservative", "m": "conservative"}[letter])
        if letter == "m":
            answer["adjustments"] = [{"weight": "w_coll", "level": "I", "factor": 1.8},
                                     {"weight": "w_dis", "level": "III", "factor": 0.5}]
        return BackendAnswer(json.dumps(answer), 0.0, None, None, "scripted", "scripted")

    def close(self) -> None:
        pass


def _run(scene, script: str, switch_after: int, min_dwell_s: float = 0.0):
    s, jpeg = scene
    backend = Scripted(script)
    stream = StyleStream(backend, "scripted://", shots=0, switch_after=switch_after, min_dwell_s=min_dwell_s)
    out = []
    for k in range(len(script)):
        assert stream.tick(5.0 * k, s, jpeg)
        decision, update = wait_result(stream)
        assert decision.accepted
        out.append((decision.style[0], decision.held, None if update is None else update.style[0]))
    return stream, backend, out


def test_a_bolder_switch_waits_for_answers_in_a_row_caution_does_not_and_the_backend_is_told(scene):
    stream, backend, out = _run(scene, "acacaacaa", switch_after=2)
    assert out == [("a", False, "a"), ("c", False, "c"), ("a", True, None), ("c", False, "c"),
                   ("a", True, None), ("a", False, "a"), ("c", False, "c"), ("a", True, None),
                   ("a", False, "a")]
    assert backend.told == [None, "aggressive", "conservative", "conservative", "conservative",
                            "conservative", "aggressive", "conservative", "conservative"]
    assert (stream.held, stream.switches) == (3, 4)
    status = stream.status(45.0)
    assert (status.held, status.switches) == (3, 4)
    stream.reset_clock()  # a new episode starts with no style in force
    assert stream.in_force is None


def test_a_style_dwells_before_it_is_left_unless_caution_is_urgent(scene):
    # answers every 5 s; dwell 15 s: the mild caution at 5 s is held (aggressive in force 5 s), the
    # one at 15 s switches; the bolder answers at 20 and 25 s wait out the dwell, the one at 30 s
    # switches; the urgent caution at 35 s switches at once
    stream, _, out = _run(scene, "ammmaaaca", switch_after=2, min_dwell_s=15.0)
    assert out == [("a", False, "a"), ("c", True, None), ("c", True, None), ("c", False, "c"),
                   ("a", True, None), ("a", True, None), ("a", False, "a"), ("c", False, "c"),
                   ("a", True, None)]
    assert (stream.held, stream.switches) == (5, 3)
    stream.reset_clock()  # a new episode: nothing dwells
    assert stream.in_force is None and stream.in_force_since_s is None


def test_strength_reads_the_level_i_factors():
    f = _random_facts(random.Random(5))
    mild = judges.driver_judgement(f)  # whichever style, its factors grow with the judge's sureness
    extreme = parse_answer(json.dumps(judges.extreme_answer("conservative")))
    assert strength(extreme) == 1.0
    assert 0.0 <= strength(parse_answer(json.dumps(mild))) <= 1.0
    no_level_i = parse_answer(json.dumps({"style": "conservative", "rationale": "r", "adjustments": [
        {"weight": "w_dis", "level": "III", "factor": 0.5}]}))
    assert strength(no_level_i) == 0.0


@pytest.mark.parametrize("bad", [-1.0, float("inf"), float("nan")])
def test_min_dwell_must_be_a_finite_number_from_zero(bad):
    with pytest.raises(ValueError, match="min_dwell_s"):
        StyleStream(Scripted(""), "scripted://", min_dwell_s=bad)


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


def test_the_preference_reaches_the_prompt_and_the_backend_and_a_bad_one_is_refused(scene):
    s, jpeg = scene
    backend = Scripted("aa")
    stream = StyleStream(backend, "scripted://", shots=0)
    stream.set_preference("  in a hurry ")
    assert stream.tick(0.0, s, jpeg)
    decision, _ = wait_result(stream)
    assert '- the passenger\'s preference: "in a hurry"' in decision.question
    assert backend.preferences == ["in a hurry"] and stream.status(0.0).preference == "in a hurry"
    stream.set_preference("")  # cleared
    assert stream.tick(5.0, s, jpeg)
    decision, _ = wait_result(stream)
    assert "preference" not in decision.question and backend.preferences[-1] is None
    for bad in ("x" * 201, "relaxed\x1b[2J", 3):
        with pytest.raises(ValueError, match="preference"):
            stream.set_preference(bad)
    assert stream.preference is None  # nothing half-applied


def test_relaxed_leans_one_step_towards_conservative_and_hurry_the_other_way_within_the_levels():
    from services.common import weights
    from services.style.answer import Decision, parse_answer
    from services.style.preference import lean

    assert (lean("relaxed"), lean("I am NOT in a hurry"), lean("in a hurry"), lean("sing a song")) == (-1, -1, 1, 0)
    rng, moved = random.Random(5), {"relaxed": 0, "in a hurry": 0}
    for _ in range(400):
        f = _random_facts(rng)
        plain = judges.oracle_answer(f)["style"]
        for preference, towards in (("relaxed", "conservative"), ("in a hurry", "aggressive")):
            for answer in (judges.oracle_answer(f, preference=preference),
                           judges.driver_judgement(f, preference=preference)):
                decision = parse_answer(json.dumps(answer))
                assert isinstance(decision, Decision)  # factors inside their level ranges
                weights.apply(weights.BASE_WEIGHTS, decision.adjustments)
            leaned = judges.oracle_answer(f, preference=preference)["style"]
            assert leaned == plain or leaned == towards  # never the other way
            moved[preference] += leaned != plain
            for judge in (judges.oracle_answer, judges.driver_judgement):  # same style: surer factors
                base, asked = judge(f), judge(f, preference=preference)
                if base["style"] == asked["style"]:
                    factor = {a["weight"]: a["factor"] for a in base["adjustments"]}
                    for a in asked["adjustments"]:
                        if a["weight"] in factor and a["level"] != "III":
                            push = 1 if asked["style"] == towards else -1
                            assert push * (a["factor"] - factor[a["weight"]]) >= 0, (preference, a)
    assert moved["relaxed"] > 0 and moved["in a hurry"] > 0


def test_the_benchmark_hands_the_steadiness_options_to_its_stream_and_refuses_bad_ones():
    from services.eval.style_authority import hook_factory

    hook = hook_factory("mock://", switch_after=3, min_dwell_s=0.0)()
    assert (hook.stream.switch_after, hook.stream.min_dwell_s) == (3, 0.0)
    plain = hook_factory("mock://")()
    assert (plain.stream.switch_after, plain.stream.min_dwell_s) == (2, 15.0)  # the service's defaults
    for bad in ({"switch_after": 0}, {"min_dwell_s": float("nan")}, {"min_dwell_s": "5"}):
        with pytest.raises(ValueError, match="switch_after|min_dwell_s"):
            hook_factory("mock://", **bad)
