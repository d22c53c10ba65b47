"""Reports as strict JSON written atomically; run directories never shared."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from services.common import jsonio
from services.common.runs import new_run_dir

REPO = Path(__file__).resolve().parents[1]


def strict_load(text: str):
    """json.loads refusing NaN / Infinity (what jq, browsers and strict parsers do)."""
    def refuse(name: str):
        raise ValueError(f"{name} is not JSON")
    return json.loads(text, parse_constant=refuse)


def test_non_finite_figures_are_null() -> None:
    data = {"a": math.nan, "b": [1.0, math.inf, -math.inf], "c": np.float64("nan"), "d": np.int64(3),
            "e": np.array([1.5, np.nan]), "f": (2.0, "x")}
    assert strict_load(jsonio.dumps(data)) == {"a": None, "b": [1.0, None, None], "c": None, "d": 3,
                                               "e": [1.5, None], "f": [2.0, "x"]}


def test_write_atomic_replaces_whole_and_leaves_no_temporary(tmp_path: Path) -> None:
    out = tmp_path / "deep" / "summary.json"
    jsonio.write_atomic(out, {"v": 1})
    jsonio.write_atomic(out, {"v": math.nan})
    assert strict_load(out.read_text()) == {"v": None}
    assert os.listdir(out.parent) == ["summary.json"]
    with pytest.raises(TypeError):  # not serialisable: the old file stays as it was
        jsonio.write_atomic(out, {"v": object()})
    assert strict_load(out.read_text()) == {"v": None} and os.listdir(out.parent) == ["summary.json"]


def test_eval_reports_are_strict_json(tmp_path: Path) -> None:
    from services.eval.closed_loop import aggregate
    from services.eval.report import write_reports

    report = aggregate("highway-4-2.0", "fts", [], [])  # no episode: every rate is NaN
    path = write_reports([report], tmp_path / "r.json")
    assert strict_load(path.read_text())["success_rate"] is None


def test_the_shipped_results_are_strict_json() -> None:
    files = sorted((REPO / "results").glob("**/*.json"))
    assert files
    bad = []
    for path in files:
        try:
            strict_load(path.read_text())
        except ValueError as exc:
            bad.append(f"{path.name}: {exc}")
    assert not bad, bad


def test_run_directories_started_in_the_same_second_differ(tmp_path: Path) -> None:
    now = 1_800_000_000.0
    first, second, third = (new_run_dir(tmp_path, now) for _ in range(3))
    assert len({first, second, third}) == 3 and all(p.is_dir() for p in (first, second, third))
    assert second.name == first.name + "-2" and third.name == first.name + "-3"


def test_the_viz_default_recording_gets_its_own_run_directory(tmp_path: Path, monkeypatch) -> None:
    from services.viz.service import default_save_path

    monkeypatch.chdir(tmp_path)
    now = 1_800_000_000.0
    assert default_save_path(now).parent != default_save_path(now).parent
