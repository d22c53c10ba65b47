"""`comdrive` command line: one entry point, one subcommand per service or tool."""

from __future__ import annotations

import argparse
import functools
import logging
import os
import sys
from pathlib import Path

log = logging.getLogger("comdrive")


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    # highway-env's pygame asks for XDG_RUNTIME_DIR when rendering; a private one is fine.
    os.environ.setdefault("XDG_RUNTIME_DIR", f"/tmp/comdrive-xdg-{os.getuid()}")
    Path(os.environ["XDG_RUNTIME_DIR"]).mkdir(mode=0o700, exist_ok=True)


def _parse_seeds(args: argparse.Namespace) -> list[int]:
    if args.seeds < 1:
        raise SystemExit(f"comdrive: --seeds must be >= 1, got {args.seeds}")
    return list(range(args.seed_start, args.seed_start + args.seeds))


def cmd_eval(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.common import provenance
    from services.common.executors import ExecutorError
    from services.eval.closed_loop import PLANNERS, episode_executor, evaluate
    from services.common.table import table
    from services.eval.report import COMPARISON_COLUMNS, EVAL_COLUMNS, comparisons, interval_rows, write_reports
    from services.sim.scenarios import SCENARIOS, ScenarioError, get_scenario

    if args.open_loop:
        return _cmd_open_loop(args)
    meta = provenance.record(args.argv)  # the load average before the first episode
    scenarios = list(SCENARIOS) if args.scenario == "all" else args.scenario.split(",")
    planners = args.planner.split(",")
    try:
        for name in scenarios:
            get_scenario(name)
    except ScenarioError as exc:
        raise SystemExit(f"comdrive eval: {exc}") from None
    for planner in planners:
        if planner not in PLANNERS:
            raise SystemExit(f"comdrive eval: unknown planner {planner!r}; valid: {', '.join(PLANNERS)}")
    seeds = _parse_seeds(args)
    if min(seeds) < 1000:
        log.warning("seeds below 1000 are reserved for training data")
    style_factory = None
    if args.style:
        from services.eval.style_hook import InProcessStyle
        from services.style.backends import make_backend

        try:
            make_backend(args.style).close()
        except ValueError as exc:
            raise SystemExit(f"comdrive eval: {exc}") from None
        style_factory = functools.partial(InProcessStyle, args.style)
    if args.workers < 1:
        raise SystemExit(f"comdrive eval: --workers must be >= 1, got {args.workers}")
    cycle_factory = _diffusion_cycle_factory(args)
    for planner in planners:
        if planner.startswith("diffusion"):
            cycle_factory(planner)()  # fail on a bad checkpoint before any episode runs
    reports = []
    try:
        pool = episode_executor(args.workers, args.executor, args.ray_address)
    except ExecutorError as exc:
        raise SystemExit(f"comdrive eval: {exc}") from None
    try:
        for scenario in scenarios:
            for planner in planners:
                bar = tqdm(total=len(seeds), desc=f"{planner} on {scenario}", unit="ep", file=sys.stderr)

                def progress(seed: int, summary: dict) -> None:
                    bar.update(1)
                    bar.set_postfix(seed=seed, ok=summary["success"], v=f"{summary['mean_speed_mps']:.1f}")

                report = evaluate(
                    scenario, planner, seeds, progress=progress, style_hook_factory=style_factory,
                    cycle_factory=cycle_factory(planner) if planner.startswith("diffusion") else None,
                    pool=pool,
                )
                bar.close()
                if args.style:
                    report["style_backend"] = args.style
                reports.append(report)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    print(table(*interval_rows(reports, EVAL_COLUMNS)))
    compared = comparisons(reports)  # each planner against the scenario's first, on the same seeds
    if compared:
        print("\nPaired differences on the same seeds (planner − vs), 95 % bootstrap intervals:")
        print(table(*interval_rows(compared, COMPARISON_COLUMNS)))
    if args.out:
        print(f"wrote {write_reports(reports, args.out, {**meta, 'comparisons': compared} if compared else meta)}")
    return 0


def _diffusion_cycle_factory(args: argparse.Namespace):
    """planner name -> a picklable PlanningCycle factory for the diffusion planners
    (``closed_loop.cycle_builder``: the cycle is built once per process and reused, the runner
    resets it every episode); a bad checkpoint is one line when the factory is called."""
    from services.eval.closed_loop import cycle_builder
    from services.planner.core import diffusion_options

    def factory(planner: str):
        try:
            options = diffusion_options(args)
        except ValueError as exc:  # a bad --noise-scale, --n-anchors, ...
            raise SystemExit(f"comdrive eval: {exc}") from None
        build = cycle_builder(planner, checkpoint=args.checkpoint, options=options)
        return functools.partial(_checked_cycle, build)

    return factory


def _checked_cycle(build):
    """``build()``, a bad checkpoint or option as one line (picklable: a worker may call it)."""
    try:
        return build()
    except ValueError as exc:  # CheckpointError is a ValueError
        raise SystemExit(f"comdrive eval: {exc}") from None


def _cmd_open_loop(args: argparse.Namespace) -> int:
    from services.eval.open_loop import run_from_args

    return run_from_args(args)


def cmd_collect(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.eval.collect import SCENARIO_NAMES, collect

    scenarios = args.scenarios.split(",") if args.scenarios else list(SCENARIO_NAMES)
    bars: dict[str, tqdm] = {}

    def progress(split: str, done: int, total: int) -> None:
        if split not in bars:
            bars[split] = tqdm(total=total, desc=f"collect {split}", unit="ep", file=sys.stderr)
        bars[split].update(1)
        if bars[split].n >= total:
            bars[split].close()  # its elapsed time is this split's, not the whole run's

    try:
        meta = collect(
            Path(args.out),
            scenarios,
            {"train": args.train, "val": args.val, "test": args.test},
            workers=args.workers,
            progress=progress,
            executor=args.executor,
            ray_address=args.ray_address,
        )
    except ValueError as exc:
        raise SystemExit(f"comdrive collect: {exc}") from None
    for bar in bars.values():
        bar.close()
    from services.common.table import table

    rows = [{"split": k, **v} for k, v in meta["splits"].items()]
    print(table(rows, [("split", "split", "s"), ("episodes", "episodes", "d"), ("samples", "samples", "d")]))
    print(f"wrote {args.out}")
    return 0


def _missing(name: str, exc: Exception) -> int:
    raise SystemExit(f"comdrive {name}: not available ({exc})")


def _service(module: str):
    """(add_arguments, run) of a service or tool module, imported on use."""
    import importlib

    mod = importlib.import_module(module)
    return mod.add_arguments, mod.run


#: subcommand -> (module with add_arguments/run, help)
SERVICE_COMMANDS: dict[str, tuple[str, str]] = {
    "up": ("services.launch.up", "start the whole stack, run a scenario, print the summary"),
    "sim": ("services.sim.service", "sim service: highway-env on the bus"),
    "planner": ("services.planner.service", "planner service: diffusion/FTS + DATS scorer + tracker, 10 Hz"),
    "style": ("services.style.service", "style service: VLM every 5 s -> scorer weight updates"),
    "viz": ("services.viz.service", "viz service: rerun recording / live viewer"),
    "ablate": ("services.eval.ablation", "ablation tables: open (and closed) loop per planner variant"),
    "bench": ("services.bench.cli", "benchmarks: bus hop, stack vs in-process, planner cycle"),
    "train": ("services.planner.diffusion.cli_train", "train the diffusion planner on collected expert data"),
    "report": ("services.report.cli", "render docs/results/ from the result JSON files (command, commit, machine each)"),
}


#: The commands that run highway-env, in this process or in the processes they start.
SIM_COMMANDS = ("eval", "collect", "up", "sim", "ablate", "bench")
REFERENCE_SIM_HELP = ("step the traffic with highway-env's own code instead of the fast step of "
                      "services/sim/traffic.py (the same episodes, slower; $COMDRIVE_REFERENCE_SIM=1 does the same)")


def _add_group(sub, name: str, help_text: str, commands: dict[str, tuple[str, str, str, str]]) -> None:
    """A subcommand with sub-subcommands: {verb: (module, add_fn, run_fn, help)}."""
    import importlib

    group = sub.add_parser(name, help=help_text).add_subparsers(dest="verb", required=True)
    for verb, (module, add_fn, run_fn, verb_help) in commands.items():
        p = group.add_parser(verb, help=verb_help)
        mod = importlib.import_module(module)
        getattr(mod, add_fn)(p)
        p.set_defaults(func=getattr(mod, run_fn))


def build_parser() -> argparse.ArgumentParser:
    from services.common.executors import add_executor_arguments
    from services.planner.core import add_diffusion_arguments

    parser = argparse.ArgumentParser(prog="comdrive", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("eval", help="closed-loop evaluation of a planner (in-process, no bus)")
    p.add_argument("--planner", default="fts", help="expert | fts | diffusion | diffusion-avg (comma-separated for several)")
    p.add_argument("--scenario", default="highway-4-2.0", help="a preset, several comma-separated, or 'all'")
    p.add_argument("--seeds", type=int, default=10, help="number of episodes")
    p.add_argument("--seed-start", type=int, default=1000, help="first seed (< 1000 is training data)")
    p.add_argument("--out", help="write the JSON report here")
    p.add_argument("--workers", type=int, default=1,
                   help="episodes spread over this many spawned processes, one torch thread each "
                        "(the report equals the serial one but for the latencies)")
    add_executor_arguments(p)
    p.add_argument("--style", metavar="BACKEND_URL", default=None,
                   help="run the style stream in-process with this backend (e.g. mock://)")
    p.add_argument("--checkpoint", default=None, help="diffusion checkpoint (default: the shipped one)")
    p.add_argument("--n-anchors", type=int, default=8, help="diffusion candidates per cycle")
    p.add_argument("--sampler", choices=("ddim", "truncated"), default="ddim")
    add_diffusion_arguments(p)
    p.add_argument("--open-loop", action="store_true", help="open-loop metrics on the test split of --data")
    p.add_argument("--data", default="data/expert", help="dataset directory (open loop)")
    p.add_argument("--stride", type=int, default=5, help="open loop: every K-th step of the test episodes")
    p.add_argument("--warmup-steps", type=int, default=None,
                   help="open loop: steps at an episode's start reported apart as cold start "
                        "(default: the oldest history offset, 10; 0 counts every sample)")
    p.set_defaults(func=cmd_eval)

    for name, (module, help_text) in SERVICE_COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        try:
            add_arguments, run = _service(module)
        except ImportError as exc:  # a service whose module is missing still lists
            p.set_defaults(func=lambda _a, _e=exc, _n=name: _missing(_n, _e))
            continue
        add_arguments(p)
        p.set_defaults(func=run)

    _add_group(sub, "fewshot", "few-shot dataset tools", {
        "build": ("services.eval.fewshot_build", "add_arguments", "run", "render and label few-shot examples"),
        "check": ("services.eval.fewshot_build", "add_check_arguments", "run_check", "validate an example set"),
        "relabel": ("services.eval.fewshot_build", "add_relabel_arguments", "run_relabel",
                    "rewrite built examples' answers after a labelling-rule change"),
    })
    _add_group(sub, "prompts", "prompt tools", {
        "eval": ("services.style.prompt_eval", "add_arguments", "run", "score templates on a labelled set"),
    })

    p = sub.add_parser("collect", help="expert rollouts → diffusion-planner dataset (seeds < 1000)")
    p.add_argument("--out", default="data/expert", help="output directory")
    p.add_argument("--scenarios", help="comma-separated (default: all five)")
    p.add_argument("--train", type=int, default=80, help="train episodes per scenario (seeds 0-799; 0 skips the split)")
    p.add_argument("--val", type=int, default=10, help="val episodes per scenario (seeds 800-899; 0 skips)")
    p.add_argument("--test", type=int, default=10, help="test episodes per scenario (seeds 900-999; 0 skips)")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    add_executor_arguments(p)
    p.set_defaults(func=cmd_collect)

    # every command that steps highway-env takes it, before or after its name
    parser.add_argument("--reference-sim", action="store_true", help=REFERENCE_SIM_HELP)
    for name in SIM_COMMANDS:
        sub.choices[name].add_argument("--reference-sim", action="store_true", default=argparse.SUPPRESS,
                                       help=REFERENCE_SIM_HELP)
    return parser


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
