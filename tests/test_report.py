"""The committed docs/results/ pages are what `comdrive report` renders from results/ now, and
the README's topic table is the key registry's."""

from __future__ import annotations

import json
from pathlib import Path

from services.common import keyexprs
from services.report import cli as report
from services.report.pages import PAGES
from services.report.provenance import NOT_RECORDED

ROOT = Path(__file__).resolve().parents[1]
RESULTS, DOCS = ROOT / "results", ROOT / "docs" / "results"


def test_committed_results_pages_equal_a_fresh_rendering() -> None:
    pages = report.render(RESULTS, DOCS)
    on_disk = {p.name for p in DOCS.glob("*.md")}
    assert on_disk == set(pages), f"docs/results/ has {sorted(on_disk)}, the report renders {sorted(pages)}"
    stale = [name for name, text in pages.items() if (DOCS / name).read_text() != text]
    assert not stale, f"out of date: {stale}; run: comdrive report results/ --out docs/results/"


def test_every_result_json_is_on_a_page_and_every_page_file_exists() -> None:
    named = {s.file for p in PAGES for s in p.sections}
    on_disk = {p.name for p in RESULTS.glob("*.json")}
    assert on_disk - named == set(), "results/ files that no page in services/report/pages.py names"
    assert named - on_disk == set(), "pages name results that are not in results/"
    assert all((RESULTS / img).is_file() for p in PAGES for img in p.images)


def test_readme_topic_table_is_the_registry() -> None:
    lines = (ROOT / "README.md").read_text().splitlines()
    start = lines.index("| topic | key | type | rate | producer | consumers |")
    end = next(i for i in range(start, len(lines)) if not lines[i].startswith("|"))
    assert "\n".join(lines[start:end]) + "\n" == keyexprs.markdown_table()


def test_provenance_is_read_from_the_json_or_not_recorded(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(report, "PAGES", ())  # no registered page: every file lands on other.md
    results, out = tmp_path / "results", tmp_path / "out"
    results.mkdir()
    run = {"scenario": "highway-4-2.0", "planner": "fts", "episodes": 10, "success_rate": 1.0}
    (results / "bare.json").write_text(json.dumps({"runs": [run]}))
    (results / "made.json").write_text(json.dumps({
        "command": "comdrive bench all", "commit": "abc1234", "hop_p50_ms": 0.5,
        "machine": {"cpu_count": 2, "platform": "Linux", "python": "3.11", "load_average_at_start": [1.5, 1, 1]},
    }))
    pages = report.render(results, out)
    other = pages["other.md"]
    bare, made = other.split("## made.json")
    assert f"- command: {NOT_RECORDED}" in bare and f"- commit: {NOT_RECORDED}" in bare
    assert f"- machine: {NOT_RECORDED}" in bare
    assert "- command: `comdrive bench all`" in made and "- commit: `abc1234`" in made
    assert "2 CPUs, Linux, Python 3.11, load average 1.50 at the start" in made
    assert "| hop_p50_ms | 0.5 |" in made


def test_check_fails_on_a_stale_page(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.setattr(report, "PAGES", ())
    results, out = tmp_path / "results", tmp_path / "out"
    results.mkdir()
    (results / "x.json").write_text(json.dumps({"figure": 1.0}))
    args = lambda *extra: report_args(str(results), "--out", str(out), *extra)  # noqa: E731
    assert report.run(args()) == 0
    (out / "other.md").write_text("edited by hand\n")
    assert report.run(args("--check")) == 1
    assert (out / "other.md").read_text() == "edited by hand\n"  # --check writes nothing
    assert "out of date" in capsys.readouterr().out


def report_args(*argv: str):
    import argparse

    parser = argparse.ArgumentParser()
    report.add_arguments(parser)
    return parser.parse_args(list(argv))
