"""Prompt evaluation: figures over the mock backend, metric arithmetic, and bad inputs."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from typing import Any

import pytest

from services.common.weights import WEIGHT_NAMES
from services.style.backends import BackendAnswer, BackendError
from services.style.fewshot import load_examples
from services.style.prompt_eval import (
    ABSENT,
    add_arguments,
    evaluate,
    levels_of,
    load_inputs,
    run,
)
from services.style.prompting import DEFAULT_TEMPLATE_DIR

REPO = Path(__file__).resolve().parents[1]
CURATED = REPO / "fewshot_dataset" / "curated"
HELDOUT = REPO / "fewshot_dataset" / "heldout"


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


@pytest.fixture()
def small_set(tmp_path: Path) -> Path:
    """Four held-out examples (two conservative, two aggressive) copied into tmp_path/set."""
    examples = load_examples(HELDOUT)
    chosen = [e for e in examples if e.answer["style"] == "conservative"][:2]
    chosen += [e for e in examples if e.answer["style"] == "aggressive"][:2]
    out = tmp_path / "set"
    out.mkdir()
    for example in chosen:
        shutil.copy(HELDOUT / f"{example.id}.json", out)
        shutil.copy(HELDOUT / example.image, out)
    return out


def _error_line(capsys: pytest.CaptureFixture) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines, "expected an error line"
    return lines[-1]


def test_mock_eval_writes_the_documented_keys(small_set: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture) -> None:
    templates = tmp_path / "variant"
    shutil.copytree(DEFAULT_TEMPLATE_DIR, templates)
    out = tmp_path / "report.json"
    rc = run(_args("--backend", "mock://", "--set", str(small_set), "--template",
                   str(DEFAULT_TEMPLATE_DIR), "--template", str(templates), "--out", str(out)))
    assert rc == 0
    table = capsys.readouterr().out
    assert "prompts" in table and "variant" in table and "style_accuracy" in table
    report = json.loads(out.read_text())
    assert report["n_examples"] == 4 and report["shots"] == 3
    assert Path(report["examples"]).resolve() == CURATED.resolve()  # relative below the cwd
    assert report["command"].startswith("comdrive ") and report["commit"]
    assert report["machine"]["cpu_count"] >= 1
    assert list(report["templates"]) == ["prompts", "variant"]
    for figures in report["templates"].values():
        for key in ("valid_rate", "style_accuracy", "level_agreement", "latency_ms", "rejections"):
            assert key in figures
        assert 0.0 <= figures["valid_rate"] <= 1.0
        assert 0.0 <= figures["style_accuracy"] <= figures["valid_rate"]
        assert set(figures["level_agreement"]) == {*WEIGHT_NAMES, "mean"}
        assert all(0.0 <= v <= 1.0 for v in figures["level_agreement"].values())
        assert 0.0 <= figures["latency_ms"]["p50"] <= figures["latency_ms"]["p95"]
        assert figures["valid_rate"] == 1.0 and figures["rejections"] == {}


def test_rejections_are_counted(small_set: Path, tmp_path: Path) -> None:
    out = tmp_path / "report.json"
    assert run(_args("--backend", "mock://?malformed=1", "--set", str(small_set), "--shots", "0",
                     "--out", str(out))) == 0
    figures = json.loads(out.read_text())["templates"]["prompts"]
    assert figures["valid_rate"] == 0.0 and figures["style_accuracy"] == 0.0
    assert sum(figures["rejections"].values()) == 4
    assert set(figures["rejections"]) <= {"malformed_json", "schema"}


class _Oracle:
    """Answers each image with a fixed text (the label, or a failure)."""

    name = "oracle"

    def __init__(self, answers: dict[bytes, Any]) -> None:
        self.answers = answers

    def ask(self, image_jpeg: bytes, messages: list[dict], schema: dict,
            timeout_s: float) -> BackendAnswer:
        answer = self.answers[image_jpeg]
        if isinstance(answer, BackendError):
            raise answer
        return BackendAnswer(answer, 0.001, None, None, "oracle", "oracle")

    def close(self) -> None:
        pass


def test_metrics_arithmetic(small_set: Path) -> None:
    evaluated, pool, builders = load_inputs(small_set, CURATED, [DEFAULT_TEMPLATE_DIR], 2)
    images = {e.id: (small_set / e.image).read_bytes() for e in evaluated}
    first, second, third, fourth = evaluated
    flipped = dict(second.answer, style="conservative" if second.answer["style"] == "aggressive"
                   else "aggressive", adjustments=[])
    answers = {
        images[first.id]: json.dumps(first.answer),  # exactly the label
        images[second.id]: json.dumps(flipped),  # wrong style, every weight absent
        images[third.id]: "no json here",
        images[fourth.id]: BackendError("timeout", "too slow"),
    }
    figures = evaluate(_Oracle(answers), small_set, evaluated, pool, builders, 2)["prompts"]
    assert figures["valid_rate"] == 0.5
    assert figures["style_accuracy"] == 0.25
    assert figures["rejections"] == {"backend_timeout": 1, "malformed_json": 1}
    truth = levels_of(second.answer["adjustments"])
    for weight in WEIGHT_NAMES:
        expected = (1 + (truth[weight] == ABSENT)) / 4
        assert figures["level_agreement"][weight] == pytest.approx(expected), weight


def test_levels_of_marks_absent() -> None:
    levels = levels_of([{"weight": "w_coll", "level": "I", "factor": 2.0}])
    assert levels["w_coll"] == "I" and levels["w_lat"] == ABSENT
    assert len(levels) == len(WEIGHT_NAMES)


@pytest.mark.parametrize("spelling", ["{curated}", "{curated}/", "{curated}/../curated"])
def test_refuses_same_dir_for_set_and_examples(spelling: str, tmp_path: Path,
                                               capsys: pytest.CaptureFixture) -> None:
    same = spelling.format(curated=CURATED)
    rc = run(_args("--backend", "mock://", "--set", same, "--examples", str(CURATED),
                   "--out", str(tmp_path / "r.json")))
    assert rc == 2
    assert "same directory" in _error_line(capsys)
    # the default pool is the curated set, so evaluating it is refused as well
    assert run(_args("--backend", "mock://", "--set", str(CURATED),
                     "--out", str(tmp_path / "r.json"))) == 2
    assert not (tmp_path / "r.json").exists()


def test_broken_template_is_one_error(small_set: Path, tmp_path: Path,
                                      capsys: pytest.CaptureFixture) -> None:
    broken = tmp_path / "broken"
    shutil.copytree(DEFAULT_TEMPLATE_DIR, broken)
    (broken / "question.md.j2").write_text("speed {{ facts.speed_mps \n")
    rc = run(_args("--backend", "mock://", "--set", str(small_set), "--template", str(broken),
                   "--out", str(tmp_path / "r.json")))
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("comdrive prompts eval: template ") and "question.md.j2:1" in err[0]


@pytest.mark.parametrize(
    ("argv", "in_message"),
    [
        (["--set", "{tmp}/missing"], "not found"),
        (["--set", "{tmp}/empty"], "no examples"),
        (["--set", "{set}", "--template", "{tmp}/nope"], "template directory not found"),
        (["--set", "{set}", "--examples", "{tmp}/missing"], "not found"),
        (["--set", "{set}", "--shots", "-1"], "--shots"),
        (["--set", "{set}", "--backend", "carrier-pigeon://"], "invalid backend"),
    ],
)
def test_bad_inputs_exit_2(argv: list[str], in_message: str, small_set: Path, tmp_path: Path,
                           capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "empty").mkdir()
    values = [a.format(tmp=tmp_path, set=small_set) for a in argv]
    if "--backend" not in values:
        values += ["--backend", "mock://"]
    rc = run(_args(*values, "--out", str(tmp_path / "r.json")))
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and in_message in err[0], err
