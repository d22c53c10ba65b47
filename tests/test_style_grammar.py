"""The answer schema compiled by a real grammar engine (llguidance, the structured-output engine
of guidance and of llama.cpp's and vLLM's llguidance back ends): a decoder constrained by it
cannot write an answer that :func:`parse_answer` refuses for its adjustments.

The tokenizer is byte-level (one token per byte plus an end token), so every text the grammar
admits is reachable and every sampled answer is exactly what the grammar allowed.
"""

from __future__ import annotations

import collections
import json
import random

import llguidance
import numpy as np
import pytest

from services.common import weights
from services.style.answer import Decision, Rejection, answer_schema, factor_grid, parse_answer

EOS = 256
_WHITESPACE = frozenset(b" \t\n\r")
_QUOTE = ord('"')


class _ByteTokenizer:
    """What :class:`llguidance.TokenizerWrapper` needs: token bytes, the end token, encode."""

    def __init__(self) -> None:
        self.tokens = [bytes([i]) for i in range(256)] + [b"<|end|>"]
        self.eos_token_id = EOS
        self.bos_token_id = None
        self.special_token_ids = [EOS]  # else its bytes would count as text

    def __call__(self, text: bytes | str) -> list[int]:
        return list(text if isinstance(text, bytes) else text.encode("utf-8"))


@pytest.fixture(scope="module")
def grammar_matcher() -> llguidance.LLMatcher:
    tokenizer = llguidance.LLTokenizer(llguidance.TokenizerWrapper(_ByteTokenizer()))
    grammar = llguidance.LLMatcher.grammar_from_json_schema(json.dumps(answer_schema()))
    is_error, messages = llguidance.LLMatcher.validate_grammar_with_warnings(grammar, tokenizer)
    assert not is_error, messages
    matcher = llguidance.LLMatcher(tokenizer, grammar, log_level=0)
    assert not matcher.is_error(), matcher.get_error()
    return matcher


def admits(fresh: llguidance.LLMatcher, text: str) -> bool:
    """Whether the grammar admits ``text`` as a whole answer (then the end token)."""
    matcher = fresh.deep_copy()
    return matcher.consume_tokens(list(text.encode("utf-8"))) and matcher.consume_token(EOS)


def _answer(adjustments, style: str = "conservative") -> str:
    """An answer as json.dumps writes it, except that a whole factor is written ``2``, not
    ``2.0`` (as the grammar does: the refusals below are then for the rule, not the digits)."""
    return json.dumps({"style": style, "adjustments": adjustments, "rationale": "r"}).replace(".0,", ",").replace(".0}", "}")


def _by_weight(**entries) -> dict:
    return {w: entries.get(w) for w in weights.BASE_WEIGHTS}


#: Answers that break a rule, each in the schema's form keyed by weight (an object written with
#: a key twice cannot come from json.dumps: spliced by hand) and in the list form.
_W_COLL_TWICE = _answer(_by_weight(w_coll={"level": "I", "factor": 2.0})).replace(
    '"w_coll": {"level": "I", "factor": 2}',
    '"w_coll": {"level": "I", "factor": 2}, "w_coll": {"level": "I", "factor": 3}',
)
RULE_BREAKING = {
    "level II x 1.55": [
        _answer(_by_weight(w_dev={"level": "II", "factor": 1.55})),
        _answer([{"weight": "w_dev", "level": "II", "factor": 1.55}]),
    ],
    "level I x 0.5": [
        _answer(_by_weight(w_lon={"level": "I", "factor": 0.5})),
        _answer([{"weight": "w_lon", "level": "I", "factor": 0.5}]),
    ],
    "level III x 2.0": [
        _answer(_by_weight(w_speed={"level": "III", "factor": 2.0})),
        _answer([{"weight": "w_speed", "level": "III", "factor": 2.0}]),
    ],
    "w_coll at level III x 0.1": [
        _answer(_by_weight(w_coll={"level": "III", "factor": 0.1})),
        _answer([{"weight": "w_coll", "level": "III", "factor": 0.1}]),
    ],
    "w_coll twice": [
        _W_COLL_TWICE,
        _answer([{"weight": "w_coll", "level": "I", "factor": 2.0},
                 {"weight": "w_coll", "level": "I", "factor": 3.0}]),
    ],
}


def test_the_grammar_admits_a_valid_answer_written_the_same_way(grammar_matcher) -> None:
    """The control for the test below: the same writing, rules kept, is admitted."""
    good = _answer(_by_weight(w_coll={"level": "I", "factor": 2.0}, w_dev={"level": "II", "factor": 1.2},
                              w_speed={"level": "III", "factor": 0.5}))
    assert admits(grammar_matcher, good)
    assert isinstance(parse_answer(good), Decision)


@pytest.mark.parametrize("kind", sorted(RULE_BREAKING))
def test_the_grammar_refuses_rule_breaking_answers(grammar_matcher, kind: str) -> None:
    for text in RULE_BREAKING[kind]:
        assert isinstance(parse_answer(text), Rejection), text  # the rules themselves
        assert not admits(grammar_matcher, text), f"the grammar admits {kind}: {text}"


def _allowed(matcher: llguidance.LLMatcher) -> np.ndarray:
    """Token ids the matcher allows next."""
    mask = np.frombuffer(matcher.compute_bitmask(), dtype=np.uint8)
    bits = np.unpackbits(mask, bitorder="little")[: EOS + 1]
    return np.flatnonzero(bits)


def sample_answer(fresh: llguidance.LLMatcher, rng: random.Random, max_tokens: int = 4000) -> bytes:
    """One answer drawn from the grammar: forced bytes as they come, otherwise a uniform choice
    among the allowed tokens, with whitespace rarely and a closing quote often (so free text
    stays short); every choice is one the grammar allowed."""
    matcher = fresh.deep_copy()
    out = bytearray()
    for _ in range(max_tokens):
        if matcher.is_stopped():
            break
        forced = matcher.compute_ff_tokens()
        if forced:
            assert matcher.consume_tokens(forced), matcher.get_error()
            out += bytes(t for t in forced if t != EOS)
            continue
        allowed = [int(t) for t in _allowed(matcher)]
        assert allowed, matcher.get_error()
        if EOS in allowed:
            token = EOS
        else:
            solid = [t for t in allowed if t not in _WHITESPACE]
            if _QUOTE in solid and len(solid) > 50 and rng.random() < 0.3:  # inside a string
                token = _QUOTE
            else:
                token = rng.choice(solid if solid and rng.random() < 0.97 else allowed)
        assert matcher.consume_token(token), matcher.get_error()
        if token == EOS:
            break
        out.append(token)
    else:
        raise AssertionError(f"no end after {max_tokens} tokens: {bytes(out)[:200]!r}")
    return bytes(out)


@pytest.mark.slow  # fuzzing: 10,000 sampled answers
def test_answers_sampled_from_the_grammar_all_parse(grammar_matcher) -> None:
    """10,000 answers drawn from the compiled grammar, every branch of it reached: none is
    rejected by parse_answer (for range, level, weight or any other reason)."""
    rng = random.Random(19)
    rejected: collections.Counter[str] = collections.Counter()
    branches: collections.Counter[tuple[str, str]] = collections.Counter()
    factors: dict[tuple[str, str], set[float]] = collections.defaultdict(set)
    styles: collections.Counter[str] = collections.Counter()
    first_rejection = None
    for _ in range(10_000):
        text = sample_answer(grammar_matcher, rng).decode("utf-8")
        result = parse_answer(text)
        if isinstance(result, Rejection):
            rejected[result.code] += 1
            first_rejection = first_rejection or (text, result)
            continue
        styles[result.style] += 1
        adjusted = {a.weight: a for a in result.adjustments}
        for weight in weights.BASE_WEIGHTS:
            level = adjusted[weight].level if weight in adjusted else "null"
            branches[(weight, level)] += 1
            if weight in adjusted:
                factors[(weight, level)].add(adjusted[weight].factor)
    print(f"\n[grammar] 10000 sampled answers: rejected {dict(rejected) or 0}; styles {dict(styles)}; "
          f"branches reached {len(branches)}")
    assert not rejected, first_rejection
    assert set(styles) == set(weights.STYLES)
    expected = {(w, "null") for w in weights.BASE_WEIGHTS} | {
        (w, level) for w in weights.BASE_WEIGHTS for level in weights.LEVEL_RANGES if factor_grid(level, w)
    }
    assert set(branches) == expected  # every branch reached, and no other (w_coll never at III)
    assert ("w_coll", "III") not in branches
    # the grid's ends are reached, so the bounds themselves were exercised
    assert {min(factors[("w_dev", "II")]), max(factors[("w_dev", "II")])} == {1.0, 1.4}
