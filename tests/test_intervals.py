"""Intervals on the reports' figures: eval reports, their comparisons, style regimes against base,
and the rendered results pages (synthetic per-episode figures, no episode run)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.common.table import table
from services.eval import report as R
from services.eval import style_authority as SA
from services.eval.closed_loop import aggregate


def _episode(seed: int, **figures) -> dict:
    base = {"seed": seed, "steps": 300, "success": True, "collision": False, "offroad": False,
            "mean_speed_mps": 18.0 + seed % 7, "progress_m": 540.0, "comfort_rate_executed": 0.97,
            "comfort_rate_plans": 0.9, "comfort_metric": 1.0, "temporal_consistency_m": 0.1, "fallback_rate": 0.0,
            "escape_rate": 0.0, "start_rate": 0.0, "back_off_rate": 0.0, "slower_rate": 0.0, "time_headway_s_mean": 2.0,
            "time_headway_s_p10": 1.2, "headway_under_1s_share": 0.01, "lane_changes_per_km": 1.0,
            "rms_accel_mps2": 1.0, "rms_jerk_mps3": 1.5}
    return {**base, **figures}


def _report(planner: str, episodes: list[dict], **extra) -> dict:
    return {**aggregate("highway-4-2.0", planner, episodes, [1.0]), **extra}


def test_aggregate_keeps_its_figures_and_adds_their_intervals() -> None:
    episodes = [_episode(s, success=s != 1003, collision=s == 1003) for s in range(1000, 1010)]
    report = _report("fts", episodes)
    assert report["success_rate"] == 0.9 and report["episodes"] == 10
    iv = report["intervals"]
    assert iv["success_rate"]["lo"] == pytest.approx(0.596, abs=1e-3) and iv["success_rate"]["hi"] == pytest.approx(0.982, abs=1e-3)
    assert iv["collision_rate"]["value"] == pytest.approx(0.1)
    assert iv["mean_speed_mps"]["value"] == pytest.approx(report["mean_speed_mps"])
    assert iv["mean_speed_mps"]["lo"] < report["mean_speed_mps"] < iv["mean_speed_mps"]["hi"]
    assert set(R.MEAN_FIGURES) <= set(iv) and "comfort_metric" not in iv


def test_the_table_shows_each_interval_in_its_columns_format() -> None:
    report = _report("fts", [_episode(s, success=s != 1003) for s in range(1000, 1010)])
    text = table(*R.interval_rows([report], R.EVAL_COLUMNS))
    assert "0.90 [0.60, 0.98]" in text  # success, Wilson
    old = {k: v for k, v in report.items() if k != "intervals"}  # a report without intervals: as before
    assert table(*R.interval_rows([old], R.EVAL_COLUMNS)) == table([old], R.EVAL_COLUMNS)


def test_comparisons_pair_each_planner_with_the_first_on_the_seeds_both_ran() -> None:
    a = _report("expert", [_episode(s) for s in range(1000, 1010)])
    b = _report("fts", [_episode(s, mean_speed_mps=_episode(s)["mean_speed_mps"] + 0.5) for s in range(1002, 1012)])
    (c,) = R.comparisons([a, b])
    assert (c["scenario"], c["planner"], c["baseline"], c["seeds"]) == ("highway-4-2.0", "fts", "expert", 8)
    speed = c["mean_speed_mps"]
    assert speed["value"] == pytest.approx(0.5) and speed["lo"] == pytest.approx(0.5) and speed["hi"] == pytest.approx(0.5)
    assert c["success_rate"]["value"] == 0.0
    assert "+0.50 [+0.50, +0.50]" in table(*R.interval_rows([c], R.COMPARISON_COLUMNS))
    assert R.comparisons([a]) == []


def test_each_regime_is_paired_with_base_of_its_planner_and_scenario() -> None:
    seeds = range(1000, 1010)
    base = _report("fts", [_episode(s) for s in seeds], regime="base")
    slow = _report("fts", [_episode(s, mean_speed_mps=_episode(s)["mean_speed_mps"] - 3.0,
                                    time_headway_s_mean=2.0 + (s % 3)) for s in seeds], regime="conservative")
    (p,) = SA.against_base([base, slow])
    assert p["regime"] == "conservative" and p["baseline"] == "base" and p["seeds"] == 10
    assert p["mean_speed_mps"]["hi"] == pytest.approx(-3.0) and p["time_headway_s_mean"]["lo"] > 0
    assert SA.against_base([slow]) == []  # no base: nothing to pair with
    assert SA.against_base([slow], bases=[{k: v for k, v in base.items() if k != "regime"}])[0]["seeds"] == 10
    text = SA.format_paired([p])
    assert "| fts | highway-4-2.0 | conservative | base | 10 |" in text and "-3.00 [-3.00, -3.00]" in text
    row = SA.row("fts", "highway-4-2.0", "conservative", slow)
    assert "| conservative | 1.00 [0.72, 1.00] | 0/10 |" in SA.format_table([row])


def test_results_pages_show_intervals_and_paired_differences_of_results_without_them(tmp_path: Path, monkeypatch) -> None:
    from services.report import cli as report
    from services.report.pages import Page, Section

    strip = lambda r: {k: v for k, v in r.items() if k != "intervals"}  # noqa: E731  as written before intervals
    seeds = range(1000, 1010)
    expert = strip(_report("expert", [_episode(s) for s in seeds]))
    fts = strip(_report("fts", [_episode(s, mean_speed_mps=_episode(s)["mean_speed_mps"] + 1.0) for s in seeds]))
    forced = strip(_report("fts", [_episode(s, time_headway_s_mean=3.0) for s in seeds], regime="conservative"))
    results, out = tmp_path / "results", tmp_path / "out"
    results.mkdir()
    (results / "eval.json").write_text(json.dumps({"runs": [expert, fts]}))
    (results / "forced.json").write_text(json.dumps({"style_authority": {
        "rows": [SA.row("fts", "highway-4-2.0", "conservative", forced)], "reports": [forced]}}))
    monkeypatch.setattr(report, "PAGES", (Page("p.md", "P", "intro", (
        Section("eval.json", "Eval", "eval"),
        Section("forced.json", "Forced", "style-authority", baseline="eval.json"))),))
    page = report.render(results, out)["p.md"]
    assert "| highway-4-2.0 | fts | 10 | 1.00 [0.72, 1.00] |" in page
    assert "| highway-4-2.0 | fts | expert | 10 | +0.00 [+0.00, +0.00] |" in page  # fts − expert, success
    assert "+1.00 [+1.00, +1.00]" in page  # its speed
    assert "Against base weights in `results/eval.json`." in page
    assert "| fts | highway-4-2.0 | conservative | base | 10 |" in page and "+1.00 [+1.00, +1.00]" in page
    # base found in any of several files
    (results / "other.json").write_text(json.dumps({"runs": [strip(_report("expert", [_episode(s) for s in seeds]))]}))
    monkeypatch.setattr(report, "PAGES", (Page("p.md", "P", "intro", (
        Section("eval.json", "Eval", "eval"), Section("other.json", "Other", "eval"),
        Section("forced.json", "Forced", "style-authority", baseline=("other.json", "eval.json")))),))
    page = report.render(results, out)["p.md"]
    assert "Against base weights in `results/other.json`, `results/eval.json`." in page
    assert "| fts | highway-4-2.0 | conservative | base | 10 |" in page


def test_closed_loop_ablation_pairs_each_variant_with_the_first(monkeypatch) -> None:
    from services.eval import ablation
    from services.eval import closed_loop

    speeds = {"a": 0.0, "b": 2.0}
    calls = []

    def fake_evaluate(scenario, planner, seeds, cycle_factory=None):
        name = "ab"[len(calls)]
        calls.append(name)
        return _report(planner, [_episode(s, mean_speed_mps=_episode(s)["mean_speed_mps"] + speeds[name]) for s in seeds])

    monkeypatch.setattr(closed_loop, "evaluate", fake_evaluate)
    rows = ablation.closed_loop([ablation.Variant.parse("a=fts"), ablation.Variant.parse("b=fts")],
                                "highway-4-2.0", list(range(1000, 1010)))
    assert "vs_first" not in rows[0] and "per_episode" not in rows[1]
    assert rows[1]["vs_first"]["vs"] == "a" and rows[1]["vs_first"]["mean_speed_mps"]["lo"] == pytest.approx(2.0)
    assert "intervals" in rows[0]
