"""Few-shot builder: the labelling rule, a tiny build, and the committed curated/heldout sets."""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from services.common.weights import LEVEL_RANGES
from services.style.answer import Decision, parse_answer
from services.style.facts import SceneFacts
from services.style.fewshot import load_examples
from services.eval.fewshot_build import (
    MANIFEST_NAME,
    add_arguments,
    add_relabel_arguments,
    read_manifest,
    relabel,
    run,
    run_check,
    run_relabel,
)
from services.eval.fewshot_recipes import KINDS, RECIPES
from services.style.labelling import label, risk_terms

REPO = Path(__file__).resolve().parents[1]
CURATED = REPO / "fewshot_dataset" / "curated"
HELDOUT = REPO / "fewshot_dataset" / "heldout"

BASE: dict[str, Any] = {
    "kind": "highway", "speed_mps": 25.0, "lane_index": 1, "lane_count": 4,
    "n_vehicles_50m": 0, "nearest_ahead_gap_m": None, "nearest_ahead_rel_speed_mps": None,
    "nearest_behind_gap_m": None, "left_lane_free": True, "right_lane_free": True,
    "speed_min_mps": 20.0, "speed_max_mps": 30.0,
}


def facts(**changes: Any) -> SceneFacts:
    return SceneFacts(**{**BASE, **changes})


def levels(answer: dict[str, Any]) -> dict[str, tuple[str, float]]:
    return {a["weight"]: (a["level"], a["factor"]) for a in answer["adjustments"]}


# ----------------------------------------------------------------------------- labelling rule
def test_dense_traffic_is_conservative() -> None:
    answer = label(facts(n_vehicles_50m=10, nearest_ahead_gap_m=12.0,
                         nearest_ahead_rel_speed_mps=-2.0, speed_mps=15.0,
                         left_lane_free=False, right_lane_free=False))
    adj = levels(answer)
    assert answer["style"] == "conservative"
    assert adj["w_coll"] == ("I", 3.0) and adj["w_lon"] == ("I", 2.5)
    assert adj["w_dis"][0] == "III" and adj["w_lat"][0] == "II"  # boxed in: no swerving
    assert "w_speed" not in adj and "w_cent" not in adj
    assert "10 vehicles within 50 m" in answer["rationale"]


def test_free_road_is_aggressive() -> None:
    answer = label(facts())
    assert answer["style"] == "aggressive"
    assert levels(answer) == {"w_speed": ("I", 3.0), "w_dis": ("II", 1.4)}
    assert answer["rationale"].startswith("No vehicles within 50 m, no leader within 100 m")


def test_slow_leader_overtake_or_follow_depends_on_free_lane() -> None:
    slow = {"n_vehicles_50m": 2, "nearest_ahead_gap_m": 35.0, "nearest_ahead_rel_speed_mps": -3.5}
    overtake = label(facts(**slow, right_lane_free=False))
    assert overtake["style"] == "aggressive"
    assert levels(overtake)["w_lat"][0] == "III"  # lane change made cheaper
    assert "overtake" in overtake["rationale"]
    follow = label(facts(**slow, left_lane_free=False, right_lane_free=False))
    assert follow["style"] == "conservative" and levels(follow)["w_lat"][0] == "II"
    assert "closing at 3.5 m/s" in follow["rationale"]


def test_closing_fast_is_conservative_even_on_an_empty_road() -> None:
    answer = label(facts(n_vehicles_50m=1, nearest_ahead_gap_m=30.0,
                         nearest_ahead_rel_speed_mps=-10.0))  # time to collision 3 s
    assert risk_terms(facts(n_vehicles_50m=1, nearest_ahead_gap_m=30.0,
                            nearest_ahead_rel_speed_mps=-10.0)).closing == 1.0
    assert answer["style"] == "conservative"


def test_a_crowd_beside_counts_only_as_much_as_the_leader_is_near() -> None:
    crowd = {"n_vehicles_50m": 9, "speed_mps": 16.0, "nearest_ahead_rel_speed_mps": 3.0,
             "left_lane_free": False, "right_lane_free": True}
    open_ahead = risk_terms(facts(**crowd, nearest_ahead_gap_m=60.0))  # 3.75 s, pulling away
    assert open_ahead.crowding == 0.0
    assert label(facts(**crowd, nearest_ahead_gap_m=60.0))["style"] == "aggressive"
    assert label(facts(**crowd, nearest_ahead_gap_m=None))["style"] == "aggressive"
    halfway = risk_terms(facts(**crowd, nearest_ahead_gap_m=36.0))  # 2.25 s: half counts
    assert halfway.crowding == pytest.approx(0.5) and halfway.headway == 0.0
    close = facts(**crowd, nearest_ahead_gap_m=24.0)  # 1.5 s: the crowd counts in full
    assert risk_terms(close).crowding == 1.0 and label(close)["style"] == "conservative"
    # closing in under 10 s to collision: in full whatever the time gap
    closing = risk_terms(facts(**{**crowd, "nearest_ahead_rel_speed_mps": -7.0},
                               nearest_ahead_gap_m=60.0))
    assert closing.crowding == 1.0


def test_a_queue_at_walking_pace_counts_its_metres() -> None:
    """2 m behind a car at a standstill is a 0.4 s gap (speed taken at 5 m/s), not 2 s."""
    queue = risk_terms(facts(speed_mps=0.1, nearest_ahead_gap_m=2.0,
                             nearest_ahead_rel_speed_mps=0.0))
    assert queue.time_gap_s == pytest.approx(0.4) and queue.headway == 1.0
    assert risk_terms(facts(speed_mps=0.0, nearest_ahead_gap_m=12.0,
                            nearest_ahead_rel_speed_mps=0.0)).headway == 0.0


def test_roundabout_always_conservative_and_merge_raises_risk() -> None:
    ring = label(facts(kind="roundabout", speed_mps=10.0, speed_min_mps=6.0, speed_max_mps=12.0,
                       lane_count=2, lane_index=0))
    assert ring["style"] == "conservative" and levels(ring)["w_cent"][0] == "I"
    assert ring["rationale"].startswith("In a roundabout, ")
    assert label(facts(kind="merge", lane_count=2))["style"] == "aggressive"
    blocked = label(facts(kind="merge", lane_count=2, n_vehicles_50m=2, left_lane_free=False,
                          right_lane_free=False))
    assert blocked["style"] == "conservative" and blocked["rationale"].startswith("At a merge, ")


def test_every_label_is_a_valid_answer() -> None:
    rng = np.random.default_rng(0)
    for _ in range(300):
        gap = None if rng.random() < 0.3 else float(rng.uniform(0, 100))
        rel = None if gap is None else float(rng.uniform(-15, 10))
        kind = str(rng.choice(["highway", "merge", "roundabout"]))
        f = facts(kind=kind, speed_mps=float(rng.uniform(0, 35)),
                  n_vehicles_50m=int(rng.integers(0, 16)), nearest_ahead_gap_m=gap,
                  nearest_ahead_rel_speed_mps=rel, left_lane_free=bool(rng.random() < 0.5),
                  right_lane_free=bool(rng.random() < 0.5))
        answer = label(f)
        assert label(f) == answer  # deterministic
        decision = parse_answer(json.dumps(answer))
        assert isinstance(decision, Decision), decision
        for adj in answer["adjustments"]:
            low, high = LEVEL_RANGES[adj["level"]]
            assert low <= adj["factor"] <= high and round(adj["factor"], 2) == adj["factor"]
        text = answer["rationale"]
        assert text.endswith(".") and text.count(". ") == 0 and "\n" not in text


# ----------------------------------------------------------------------------- tiny build
def _args(**values: Any) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    argv = [f"--out={values.pop('out')}"]
    argv += [f"--{key.replace('_', '-')}={value}" for key, value in values.items()]
    return parser.parse_args(argv)


def test_tiny_build_loads_and_matches_the_curated_set(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "set"
    assert run(_args(out=out, per_kind=1, seed_start=20001, kinds="free-road,roundabout")) == 0
    table = capsys.readouterr().out
    assert "free-road" in table and "roundabout" in table and "total" in table
    examples = load_examples(out)
    assert len(examples) == 2
    assert {e.kind for e in examples} == {"highway", "roundabout"}
    manifest = read_manifest(out)
    assert set(manifest) == {e.id for e in examples}
    assert {row["kind"] for row in manifest.values()} == {"free-road", "roundabout"}
    for example in examples:
        image = cv2.imdecode(np.frombuffer((out / example.image).read_bytes(), np.uint8),
                             cv2.IMREAD_COLOR)
        assert image.shape == (560, 560, 3) and image.std() > 1.0
        # deterministic: the same (kind, seed) gives the committed example byte for byte
        assert (out / f"{example.id}.json").read_bytes() == (
            CURATED / f"{example.id}.json").read_bytes()
        assert example.answer == label(example.facts)


def test_build_rejects_unknown_kind(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert run(_args(out=tmp_path, kinds="free-road,rush-hour")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("comdrive fewshot build: unknown kind 'rush-hour'")


# ----------------------------------------------------------------------------- committed sets
def _seeds(directory: Path) -> set[int]:
    with (directory / MANIFEST_NAME).open(newline="") as fh:
        return {int(row["seed"]) for row in csv.DictReader(fh)}


@pytest.mark.parametrize(("directory", "minimum"), [(CURATED, 30), (HELDOUT, 20)])
def test_committed_set_loads_with_all_kinds(directory: Path, minimum: int) -> None:
    examples = load_examples(directory)
    assert len(examples) >= minimum
    manifest = read_manifest(directory)
    assert set(manifest) == {e.id for e in examples}
    assert {row["kind"] for row in manifest.values()} == set(KINDS)
    for example in examples:
        row = manifest[example.id]
        assert example.id.startswith(row["kind"] + "-")
        assert RECIPES[row["kind"]].scenario == row["scenario"]
        assert example.answer == label(example.facts), example.id
        assert example.image == f"{example.id}.jpg"
    styles = {e.answer["style"] for e in examples}
    assert styles == {"aggressive", "conservative"}


def test_committed_sets_are_disjoint_and_small() -> None:
    curated, heldout = _seeds(CURATED), _seeds(HELDOUT)
    assert not curated & heldout
    assert max(curated) < min(heldout)  # one seed range each
    assert not {e.id for e in load_examples(CURATED)} & {e.id for e in load_examples(HELDOUT)}
    total = sum(p.stat().st_size for p in (REPO / "fewshot_dataset").rglob("*") if p.is_file())
    assert total < 5 * 1024 * 1024


def test_check_command(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert run_check(argparse.Namespace(directory=str(HELDOUT))) == 0
    out = capsys.readouterr().out
    assert f"{len(load_examples(HELDOUT))} valid examples" in out and "differs from rule" in out
    (tmp_path / "bad.json").write_text("{not json")
    assert run_check(argparse.Namespace(directory=str(tmp_path))) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.json" in err[0]


# ----------------------------------------------------------------------------- relabel
def _stale_copy(tmp_path: Path, ids: list[str]) -> Path:
    """A set of committed examples whose answers are the opposite extreme of the rule's."""
    out = tmp_path / "set"
    out.mkdir()
    rows = read_manifest(CURATED)
    with (out / MANIFEST_NAME).open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(next(iter(rows.values()))), lineterminator="\n")
        writer.writeheader()
        for example_id in ids:
            writer.writerow(rows[example_id])
    for example_id in ids + ["hand-made"]:
        source = CURATED / f"{(ids[0] if example_id == 'hand-made' else example_id)}.json"
        record = json.loads(source.read_text())
        record["id"] = example_id
        stale = "conservative" if record["answer"]["style"] == "aggressive" else "aggressive"
        record["answer"] = label(facts(n_vehicles_50m=12, nearest_ahead_gap_m=5.0,
                                       left_lane_free=False, right_lane_free=False)) \
            if stale == "conservative" else label(facts())
        record.pop("image", None)
        (out / f"{example_id}.json").write_text(json.dumps(record, indent=2) + "\n")
    return out


def test_relabel_rewrites_built_answers_and_keeps_hand_made_ones(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    ids = sorted(read_manifest(CURATED))[:3]
    out = _stale_copy(tmp_path, ids)
    hand_made = (out / "hand-made.json").read_bytes()
    parser = argparse.ArgumentParser()
    add_relabel_arguments(parser)
    assert run_relabel(parser.parse_args([str(out)])) == 0
    printed = capsys.readouterr().out
    assert "3 of 4 examples relabelled" in printed and "style changed" in printed
    for example in load_examples(out):
        if example.id == "hand-made":
            continue
        assert example.answer == label(example.facts)
        # facts untouched: the committed example's answer is the rule's
        committed = json.loads((CURATED / f"{example.id}.json").read_text())
        assert example.facts.to_dict() == committed["facts"]
    assert (out / "hand-made.json").read_bytes() == hand_made
    assert relabel(out) == []  # nothing left to rewrite
    changed = relabel(out, include_hand_made=True)
    assert [c[0] for c in changed] == ["hand-made"]


def test_relabel_refuses_a_set_with_an_invalid_file_and_writes_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = _stale_copy(tmp_path, sorted(read_manifest(CURATED))[:2])
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    (out / "broken.json").write_text('{"id": "broken"}\n')
    parser = argparse.ArgumentParser()
    add_relabel_arguments(parser)
    assert run_relabel(parser.parse_args([str(out)])) == 2
    assert capsys.readouterr().err.startswith("comdrive fewshot relabel: ")
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.name != "broken.json"} == before
