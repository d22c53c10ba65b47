"""A hallucinating VLM as a regime: ``mock://?wrong=P`` and ``mock://?adversarial`` answer with a
valid update calling for the opposite style, on a share P of the ticks or on every one."""

from __future__ import annotations

import json
import random

import pytest

from services.style import judges
from services.style.answer import Decision, answer_schema, parse_answer
from services.style.backends import make_backend
from tests.test_style_authority import MESSAGES, _ego_frame, facts


def _random_facts(rng: random.Random):
    gap = rng.choice([None, rng.uniform(3.0, 90.0)])
    return facts(
        kind=rng.choice(["highway", "merge", "roundabout"]),
        speed_mps=rng.uniform(0.0, 32.0),
        n_vehicles_50m=rng.randrange(0, 12),
        nearest_ahead_gap_m=gap,
        nearest_ahead_rel_speed_mps=None if gap is None else rng.uniform(-15.0, 5.0),
        left_lane_free=rng.random() < 0.5, right_lane_free=rng.random() < 0.5,
    )


def _ask(backend, frame: bytes, f) -> Decision:
    decision = parse_answer(backend.ask(frame, MESSAGES, answer_schema(), 1.0, facts=f).text)
    assert isinstance(decision, Decision), decision
    return decision


def test_adversarial_always_calls_for_the_opposite_of_the_rule_with_a_valid_update():
    frame, rng = _ego_frame(), random.Random(4)
    right, adversarial = make_backend("mock://"), make_backend("mock://?adversarial")
    styles = set()
    for _ in range(200):
        f = _random_facts(rng)
        good, bad = _ask(right, frame, f), _ask(adversarial, frame, f)
        assert {good.style, bad.style} == {"aggressive", "conservative"}, f
        styles.add(bad.style)
    assert styles == {"aggressive", "conservative"}  # both ways, not one fixed answer


def test_wrong_share_is_drawn_per_tick_seeded_and_leaves_the_fault_draws_alone():
    frame, rng = _ego_frame(), random.Random(9)
    scenes = [_random_facts(rng) for _ in range(400)]
    right = make_backend("mock://")
    truth = [_ask(right, frame, f).style for f in scenes]
    wrong = make_backend("mock://?wrong=0.3&seed=2")
    flipped = [_ask(wrong, frame, f).style != t for f, t in zip(scenes, truth)]
    assert 0.24 < sum(flipped) / len(flipped) < 0.36
    again = make_backend("mock://?wrong=0.3&seed=2")
    assert [_ask(again, frame, f).style != t for f, t in zip(scenes, truth)] == flipped
    # faults fire on the same ticks whether or not answers are wrong
    faulty = "mock://?malformed=0.3&seed=5"
    plain, both = make_backend(faulty), make_backend(faulty + "&wrong=0.5")
    def broken(backend) -> list[bool]:
        return [not isinstance(parse_answer(backend.ask(frame, MESSAGES, {}, 1.0, facts=f).text), Decision)
                for f in scenes[:60]]
    assert broken(plain) == broken(both) and any(broken(make_backend(faulty)))


def test_the_opposite_of_an_answer_without_facts_is_valid_and_opposite():
    for style in ("aggressive", "conservative"):
        other = judges.opposite_answer(judges.extreme_answer(style))
        decision = parse_answer(json.dumps(other))
        assert isinstance(decision, Decision) and decision.style != style


@pytest.mark.parametrize(("url", "why"), [
    ("mock://?style=aggressive&wrong=0.2", "cannot be wrong"),
    ("mock://?style=conservative&adversarial", "cannot be wrong"),
    ("mock://?adversarial=maybe", "adversarial='maybe'"),
    ("mock://?wrong=1.5", "outside"),
])
def test_bad_hallucination_options_are_refused(url: str, why: str):
    with pytest.raises(ValueError, match=why):
        make_backend(url)
