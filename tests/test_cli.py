"""`comdrive`'s command line: one parser per command and per bench, modules imported on use, old
spellings still parsing, and the README's command table naming what the parsers have."""

from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from services.cli import COMMANDS, Group, _subcommands, build_parser, fill

ROOT = Path(__file__).resolve().parents[1]


def _parse(line: str) -> argparse.Namespace:
    return build_parser().parse_args(shlex.split(line))


def _help(line: str, capsys: pytest.CaptureFixture) -> str:
    with pytest.raises(SystemExit):
        _parse(f"{line} --help")
    return capsys.readouterr().out


def parser_commands() -> set[str]:
    """Every runnable command path ("up", "fewshot build", "bench soak"), from the parsers."""
    parser = build_parser()
    top = _subcommands(parser)
    out = set()
    for name, entry in COMMANDS.items():
        if isinstance(entry, Group):
            out |= {f"{name} {verb}" for verb in entry.commands}
            continue
        fill(top[name], entry)
        subs = _subcommands(top[name])
        out |= {f"{name} {sub}" for sub in subs} if subs else {name}
    return out


def readme_commands() -> set[str]:
    """The commands of the README's table: the first cell of each row, ``comdrive NAME…``."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Commands", 1)[1].split("\n## ", 1)[0]
    return {m.group(1) for m in re.finditer(r"^\| `comdrive ([a-z -]+)` \|", section, re.MULTILINE)}


def test_the_readme_table_names_every_command_and_only_those() -> None:
    readme, parsers = readme_commands(), parser_commands()
    assert "bench soak" in parsers and "fewshot check" in parsers and "open-loop" in parsers
    assert readme - parsers == set(), "in the README, not in the parser"
    assert parsers - readme == set(), "in the parser, not in the README"


def test_each_bench_has_its_own_flags_and_defaults(capsys) -> None:
    soak = _help("bench soak", capsys)
    assert "--minutes" in soak and "--sample-s" in soak
    for other in ("--messages", "--iters", "--regimes", "--seeds", "--hop-only", "--planners"):
        assert other not in soak, other
    assert _parse("bench realtime").seeds == 3
    assert _parse("bench style-authority").seeds == 10
    assert _parse("bench sim").seeds == 2
    assert (_parse("bench style-authority").seed_start, _parse("bench set-speed").seed_start) == (1000, 2000)
    assert "(default: 2000)" in _help("bench set-speed", capsys)
    with pytest.raises(SystemExit):
        _parse("bench planner --seeds 3")  # not a flag of that bench


def test_a_bare_bench_runs_all() -> None:
    assert _parse("bench").which == "all"
    args = _parse("bench --out f.json")
    assert (args.which, args.out, args.messages) == ("all", "f.json", 2000)


def test_an_unknown_bench_is_an_invalid_choice(capsys) -> None:
    with pytest.raises(SystemExit):
        _parse("bench nope")
    assert "invalid choice: 'nope'" in capsys.readouterr().err


def test_open_loop_is_its_own_command_and_the_old_spelling_says_so(capsys) -> None:
    assert "--stride" not in _help("eval", capsys)
    assert "--scenario" not in _help("open-loop", capsys)
    args = _parse("eval --open-loop --planner diffusion --data data/expert --stride 20")
    note = capsys.readouterr().err
    assert args.command == "open-loop" and (args.planner, args.stride) == ("diffusion", 20)
    assert note.count("\n") == 1 and "comdrive open-loop" in note


def test_reference_sim_before_or_after_the_command() -> None:
    assert _parse("--reference-sim bench sim").reference_sim
    assert _parse("bench sim --reference-sim").reference_sim
    assert _parse("eval --reference-sim").reference_sim
    assert not _parse("eval").reference_sim


def _cited_commands() -> set[str]:
    """The command lines that results/*.json record (their ``command`` fields)."""
    found: set[str] = set()

    def walk(value) -> None:
        if isinstance(value, dict):
            for key, item in value.items():
                if key == "command" and isinstance(item, str) and item.startswith("comdrive "):
                    found.add(item)
                else:
                    walk(item)
        elif isinstance(value, list):
            for item in value:
                walk(item)

    for path in sorted((ROOT / "results").rglob("*.json")):
        walk(json.loads(path.read_text()))
    return found


def test_a_recorded_command_runs_again_as_written() -> None:
    from services.common import provenance

    argv = ["bench", "style-authority", "--regimes", "oracle://#relaxed,oracle://#in a hurry", "--seeds", "2"]
    line = provenance.record(argv)["command"]
    assert shlex.split(line) == ["comdrive", *argv]
    assert _parse(line.removeprefix("comdrive ")).regimes == "oracle://#relaxed,oracle://#in a hurry"


def test_every_command_a_result_cites_still_parses() -> None:
    cited = _cited_commands()
    assert cited, "no result cites a command"
    for line in sorted(cited):
        _parse(line.removeprefix("comdrive "))  # SystemExit on a flag the parser no longer has


@pytest.mark.parametrize("command, absent", [
    ("sim", ("torch", "rerun")),
    ("eval", ("torch", "rerun", "zenoh")),
    ("bench", ("torch", "rerun", "zenoh")),
])
def test_a_commands_help_imports_only_what_it_needs(command: str, absent: tuple[str, ...]) -> None:
    probe = ("import contextlib, io, sys\n"
             "from services.cli import build_parser\n"
             "with contextlib.redirect_stdout(io.StringIO()):\n"
             "    try:\n"
             f"        build_parser().parse_args([{command!r}, '--help'])\n"
             "    except SystemExit:\n"
             "        pass\n"
             "print(' '.join(sorted(m for m in sys.modules if '.' not in m)))\n")
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=True)
    loaded = set(out.stdout.split())
    assert "services" in loaded  # the probe ran
    assert not loaded & set(absent), f"comdrive {command} --help imports {sorted(loaded & set(absent))}"
