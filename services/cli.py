"""`comdrive` command line: one entry point, one subcommand per service or tool.

The commands are a table (:data:`COMMANDS`): each names the module that holds its
``add_arguments`` and ``run``, and that module is imported only when its command is parsed, so
``comdrive sim`` loads neither the viz nor the planner's model. Spellings of earlier versions
still parse, with a one-line note on stderr (:data:`DEPRECATED`).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class Command:
    """A command: ``module``'s functions ``add_arguments(parser)`` and ``run(args) -> int``.
    ``sim``: it steps highway-env (here or in the processes it starts), so it takes
    ``--reference-sim``. ``default``: the sub-command a bare ``comdrive NAME`` runs."""

    module: str
    help: str
    add_arguments: str = "add_arguments"
    run: str = "run"
    sim: bool = False
    default: str | None = None


@dataclass(frozen=True)
class Group:
    """A command made of sub-commands (``comdrive fewshot build``)."""

    help: str
    commands: dict[str, Command] = field(default_factory=dict)


COMMANDS: dict[str, Command | Group] = {
    "up": Command("services.launch.up", "start the whole stack, run a scenario, print the summary", sim=True),
    "sim": Command("services.sim.service", "sim service: highway-env on the bus", sim=True),
    "planner": Command("services.planner.service", "planner service: diffusion/FTS + DATS scorer + tracker, 10 Hz"),
    "style": Command("services.style.service", "style service: VLM every 5 s -> scorer weight updates"),
    "viz": Command("services.viz.service", "viz service: rerun recording / live viewer"),
    "prefer": Command("services.style.prefer", 'tell a running stack the passenger\'s preference ("relaxed", "in a hurry")'),
    "eval": Command("services.eval.cli", "closed-loop evaluation of a planner (in-process, no bus)",
                    "add_eval_arguments", "run_eval", sim=True),
    "open-loop": Command("services.eval.cli", "open-loop metrics of a planner on the test split of a dataset",
                         "add_open_loop_arguments", "run_open_loop", sim=True),
    "collect": Command("services.eval.cli", "expert rollouts → diffusion-planner dataset (seeds < 1000)",
                       "add_collect_arguments", "run_collect", sim=True),
    "ablate": Command("services.eval.ablation", "ablation tables: open (and closed) loop per planner variant",
                      sim=True),
    "train": Command("services.planner.diffusion.cli_train", "train the diffusion planner on collected expert data"),
    "bench": Command("services.bench.cli", "benchmarks that print figures (`comdrive bench NAME --help`)",
                     sim=True, default="all"),
    "fewshot": Group("few-shot dataset tools", {
        "build": Command("services.eval.fewshot_build", "render and label few-shot examples"),
        "check": Command("services.eval.fewshot_build", "validate an example set", "add_check_arguments", "run_check"),
        "relabel": Command("services.eval.fewshot_build",
                           "rewrite built examples' answers after a labelling-rule change",
                           "add_relabel_arguments", "run_relabel"),
    }),
    "prompts": Group("prompt tools", {
        "eval": Command("services.style.prompt_eval", "score templates on a labelled set"),
    }),
    "report": Command("services.report.cli",
                      "render docs/results/ from the result JSON files (command, commit, machine each)"),
}

#: (command, old flag) -> the command it now is; the flag is dropped and a note printed
DEPRECATED: dict[tuple[str, str], str] = {
    ("eval", "--open-loop"): "open-loop",
}

REFERENCE_SIM_HELP = ("step the traffic with highway-env's own code instead of the fast step of "
                      "services/sim/traffic.py (the same episodes, slower; $COMDRIVE_REFERENCE_SIM=1 does the same)")


class _Commands(argparse._SubParsersAction):
    """Sub-commands from a table whose parsers are filled in (their module imported) only when
    chosen; an old spelling is rewritten to the new one with a note on stderr."""

    def __init__(self, *args, table: dict[str, Command | Group], **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.table = table
        self.filled: set[str] = set()
        for name, entry in table.items():
            parser = self.add_parser(name, help=entry.help, description=entry.help)
            if isinstance(entry, Group):
                parser.add_subparsers(dest="verb", metavar="COMMAND", required=True,
                                      action=_Commands, table=entry.commands)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        name, rest = values[0], list(values[1:])
        for (old, flag), new in DEPRECATED.items():
            if name == old and flag in rest:
                rest.remove(flag)
                print(f"comdrive: `{old} {flag}` is deprecated; it is now `comdrive {new}`", file=sys.stderr)
                name = new
        if name in self.table and name not in self.filled:
            self.filled.add(name)
            fill(self.choices[name], self.table[name])
        entry = self.table.get(name)
        if isinstance(entry, Command) and entry.default:
            rest = _with_default(self.choices[name], entry.default, rest)
        super().__call__(parser, namespace, [name, *rest], option_string)


def _with_default(parser: argparse.ArgumentParser, default: str, rest: list[str]) -> list[str]:
    """``rest`` with ``default`` in front where it starts with a flag or is empty, names none of
    ``parser``'s sub-commands and asks for no help (``comdrive bench --help`` lists the benches;
    ``comdrive bench nope`` is an invalid choice)."""
    if rest and not rest[0].startswith("-"):
        return rest
    if set(_subcommands(parser)) & set(rest) or {"-h", "--help"} & set(rest):
        return rest
    return [default, *rest]


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """``parser``'s sub-commands by name (none for most)."""
    return {name: sub for action in parser._actions if isinstance(action, argparse._SubParsersAction)
            for name, sub in action.choices.items()}


def fill(parser: argparse.ArgumentParser, entry: Command | Group) -> None:
    """Give ``parser`` the arguments and the ``func`` of ``entry`` (importing its module); a
    module that cannot be imported leaves a command that says so in one line."""
    if isinstance(entry, Group):
        return
    try:
        module = importlib.import_module(entry.module)
    except ImportError as exc:  # a command whose module is missing still lists
        parser.set_defaults(func=lambda _args, _exc=exc: _missing(parser.prog, _exc))
        return
    getattr(module, entry.add_arguments)(parser)
    parser.set_defaults(func=getattr(module, entry.run))
    if entry.sim:  # after the command's name (and its sub-command's) as well as before it
        for each in (parser, *_subcommands(parser).values()):
            each.add_argument("--reference-sim", action="store_true", default=argparse.SUPPRESS,
                              help=REFERENCE_SIM_HELP)


def _missing(prog: str, exc: Exception) -> int:
    raise SystemExit(f"{prog}: not available ({exc})")


def build_parser() -> argparse.ArgumentParser:
    """The ``comdrive`` parser; a command's own parser is filled in when it is parsed."""
    parser = argparse.ArgumentParser(prog="comdrive", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("--reference-sim", action="store_true", help=REFERENCE_SIM_HELP)
    parser.add_subparsers(dest="command", metavar="COMMAND", required=True, action=_Commands, table=COMMANDS)
    return parser


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    # highway-env's pygame asks for XDG_RUNTIME_DIR when rendering; a private one is fine.
    os.environ.setdefault("XDG_RUNTIME_DIR", f"/tmp/comdrive-xdg-{os.getuid()}")
    Path(os.environ["XDG_RUNTIME_DIR"]).mkdir(mode=0o700, exist_ok=True)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.reference_sim:  # the environment carries it into worker and service processes
        from services.sim.traffic import REFERENCE_ENV

        os.environ[REFERENCE_ENV] = "1"
    args.argv = list(sys.argv[1:] if argv is None else argv)  # what a result's provenance records
    _setup_logging(args.verbose)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
