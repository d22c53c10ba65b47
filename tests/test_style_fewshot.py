"""Few-shot dataset: file format, validation errors naming the file, nearest selection."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from services.style.answer import parse_answer, schema_form
from services.style.facts import SceneFacts
from services.style.fewshot import (
    KIND_MISMATCH_PENALTY,
    Example,
    FewShotError,
    distance,
    load_examples,
    select_examples,
)

FACTS: dict[str, Any] = {
    "kind": "highway", "speed_mps": 25.0, "lane_index": 1, "lane_count": 4,
    "n_vehicles_50m": 2, "nearest_ahead_gap_m": 40.0, "nearest_ahead_rel_speed_mps": 0.0,
    "nearest_behind_gap_m": None, "left_lane_free": True, "right_lane_free": True,
    "speed_min_mps": 20.0, "speed_max_mps": 30.0,
}
ANSWER = {"style": "aggressive", "rationale": "free road",
          "adjustments": [{"weight": "w_speed", "level": "I", "factor": 2.0}]}


def facts(**changes: Any) -> SceneFacts:
    return SceneFacts(**{**FACTS, **changes})


def write(directory: Path, name: str, **changes: Any) -> Path:
    record = {"id": name, "kind": "highway", "facts": dict(FACTS), "answer": ANSWER, **changes}
    path = directory / f"{name}.json"
    path.write_text(json.dumps(record))
    return path


def test_load_valid_dataset(tmp_path: Path) -> None:
    (tmp_path / "b.jpg").write_bytes(b"\xff\xd8\xff")
    write(tmp_path, "b", image="b.jpg")
    write(tmp_path, "a", facts={**FACTS, "kind": "merge"}, kind="merge")
    (tmp_path / "README.md").write_text("not an example")
    examples = load_examples(tmp_path)
    assert [e.id for e in examples] == ["a", "b"]
    assert examples[0].facts.kind == "merge" and examples[1].image == "b.jpg"
    assert parse_answer(examples[1].answer_json).to_dict() == ANSWER  # said in the schema's form
    assert json.loads(examples[1].answer_json) == schema_form(ANSWER)


def test_empty_dataset_is_empty(tmp_path: Path) -> None:
    assert load_examples(tmp_path) == []


@pytest.mark.parametrize(
    ("changes", "raw", "in_message"),
    [
        ({}, "{not json", "malformed"),
        ({"facts": {**FACTS, "speed_mps": "fast"}}, None, "$.facts.speed_mps"),
        ({"facts": {k: v for k, v in FACTS.items() if k != "lane_count"}}, None, "lane_count"),
        ({"facts": {**FACTS, "kind": "city"}}, None, "kind"),
        ({"colour": "red"}, None, "colour"),
        ({"kind": "merge"}, None, "differs from facts.kind"),
        ({"answer": {**ANSWER, "style": "sporty"}}, None, "answer rejected (schema)"),
        ({"answer": {**ANSWER, "adjustments": [{"weight": "w_coll", "level": "III",
                                                "factor": 0.5}]}}, None, "lowers_w_coll"),
        ({"image": "missing.jpg"}, None, "not found"),
        ({"image": "../escape.jpg"}, None, "plain file name"),
    ],
)
def test_bad_file_is_named(tmp_path: Path, changes: dict[str, Any], raw: str | None,
                           in_message: str) -> None:
    write(tmp_path, "good")
    bad = write(tmp_path, "bad", **changes)
    if raw is not None:
        bad.write_text(raw)
    with pytest.raises(FewShotError) as info:
        load_examples(tmp_path)
    message = str(info.value)
    assert str(bad) in message and in_message in message, message
    assert "\n" not in message


def test_duplicate_id(tmp_path: Path) -> None:
    write(tmp_path, "one")
    write(tmp_path, "two", id="one")
    with pytest.raises(FewShotError, match="duplicate id 'one'"):
        load_examples(tmp_path)


def test_missing_directory(tmp_path: Path) -> None:
    with pytest.raises(FewShotError, match="not found"):
        load_examples(tmp_path / "nope")


def _example(id_: str, **changes: Any) -> Example:
    f = facts(**changes)
    return Example(id=id_, kind=f.kind, facts=f, answer=ANSWER)


def test_select_nearest_first() -> None:
    current = facts(n_vehicles_50m=6, nearest_ahead_gap_m=12.0)
    examples = [
        _example("empty", n_vehicles_50m=0, nearest_ahead_gap_m=None),
        _example("dense", n_vehicles_50m=7, nearest_ahead_gap_m=10.0),
        _example("medium", n_vehicles_50m=3, nearest_ahead_gap_m=30.0),
        _example("dense-merge", kind="merge", n_vehicles_50m=6, nearest_ahead_gap_m=12.0),
    ]
    assert [e.id for e in select_examples(examples, current, 3)] == ["dense", "medium", "empty"]
    assert [e.id for e in select_examples(examples, current, 10)][-1] == "dense-merge"
    assert select_examples(examples, current, 0) == []
    assert distance(examples[3].facts, current) == pytest.approx(KIND_MISMATCH_PENALTY)


def test_select_ties_by_id_and_input_order_irrelevant() -> None:
    current = facts()
    twins = [_example(name) for name in ("c", "a", "b")]
    assert [e.id for e in select_examples(twins, current, 2)] == ["a", "b"]
    assert select_examples(list(reversed(twins)), current, 3) == select_examples(twins, current, 3)


def test_select_distance_is_normalised() -> None:
    """Speed counts by its place in the speed band: 2 m/s in a 10 m/s band = 0.2."""
    base = facts()
    assert distance(facts(speed_mps=27.0), base) == pytest.approx(0.2)
    assert distance(facts(nearest_ahead_gap_m=65.0), base) == pytest.approx(0.5)
    assert distance(facts(nearest_ahead_gap_m=None), base) == pytest.approx(60.0 / 50.0)
    assert distance(facts(left_lane_free=False), base) == pytest.approx(1.0)


def test_select_rejects_negative_k() -> None:
    with pytest.raises(ValueError, match="k must be"):
        select_examples([], facts(), -1)
