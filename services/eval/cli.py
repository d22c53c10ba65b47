"""The command lines of the offline evaluation: ``comdrive eval`` (closed loop, in-process),
``comdrive open-loop`` (the test split of a dataset) and ``comdrive collect`` (expert rollouts).

Each has its own parser and defaults; a bad input is one ``comdrive NAME:`` line. What runs
below gets typed values (planner names, seeds, :class:`SamplingOptions`), never the Namespace.
"""

from __future__ import annotations

import argparse
import functools
import logging
import sys
from pathlib import Path

from services.common.executors import add_executor_arguments
from services.planner.sampling_args import add_diffusion_arguments, sampling_options

log = logging.getLogger("comdrive")


# ------------------------------------------------------------------------------ eval (closed loop)
def add_eval_arguments(p: argparse.ArgumentParser) -> None:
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
                   help="run the style stream in-process with this backend (e.g. mock://; "
                        "mock://#relaxed with a passenger's preference)")
    p.add_argument("--checkpoint", default=None, help="diffusion checkpoint (default: the shipped one)")
    add_diffusion_arguments(p)


def run_eval(args: argparse.Namespace) -> int:
    from services.common import provenance
    from services.common.executors import ExecutorError
    from services.eval.closed_loop import episode_executor

    meta = provenance.record(args.argv)  # the load average before the first episode
    scenarios, planners = _scenarios_and_planners(args.scenario, args.planner)
    if args.seeds < 1:
        raise SystemExit(f"comdrive: --seeds must be >= 1, got {args.seeds}")
    seeds = list(range(args.seed_start, args.seed_start + args.seeds))
    if min(seeds) < 1000:
        log.warning("seeds below 1000 are reserved for training data")
    style_factory = _style_factory(args.style) if args.style else None
    if args.workers < 1:
        raise SystemExit(f"comdrive eval: --workers must be >= 1, got {args.workers}")
    cycles = _cycle_factories(planners, args.checkpoint, args)
    try:
        pool = episode_executor(args.workers, args.executor, args.ray_address)
    except ExecutorError as exc:
        raise SystemExit(f"comdrive eval: {exc}") from None
    try:
        reports = [_evaluate(scenario, planner, seeds, style_factory, cycles.get(planner), pool, args.style)
                   for scenario in scenarios for planner in planners]
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    _print_eval(reports, args.out, meta)
    return 0


def _scenarios_and_planners(scenario: str, planner: str) -> tuple[list[str], list[str]]:
    """``--scenario`` and ``--planner`` as lists, each name checked (one line for a bad one)."""
    from services.eval.closed_loop import PLANNERS
    from services.sim.scenarios import BENCHMARK_SCENARIOS, ScenarioError, get_scenario

    scenarios = list(BENCHMARK_SCENARIOS) if scenario == "all" else scenario.split(",")
    planners = planner.split(",")
    try:
        for name in scenarios:
            get_scenario(name)
    except ScenarioError as exc:
        raise SystemExit(f"comdrive eval: {exc}") from None
    for name in planners:
        if name not in PLANNERS:
            raise SystemExit(f"comdrive eval: unknown planner {name!r}; valid: {', '.join(PLANNERS)}")
    return scenarios, planners


def _style_factory(backend: str):
    """An in-process style stream per episode, on ``backend`` (``URL#preference`` adds the
    passenger's; a bad URL is one line)."""
    from services.eval.style_authority import hook_factory

    try:
        return hook_factory(backend)
    except ValueError as exc:
        raise SystemExit(f"comdrive eval: {exc}") from None


def _cycle_factories(planners: list[str], checkpoint: str | None, args: argparse.Namespace) -> dict:
    """planner name -> a picklable PlanningCycle factory, for the diffusion planners
    (``closed_loop.cycle_builder``: the cycle is built once per process and reused, the runner
    resets it every episode). Each is called once here, so a bad checkpoint or option fails
    before any episode runs, as one line."""
    from services.eval.closed_loop import cycle_builder

    diffusion = [p for p in planners if p.startswith("diffusion")]
    if not diffusion:
        return {}
    try:
        options = sampling_options(args)
    except ValueError as exc:  # a bad --noise-scale, --n-anchors, ...
        raise SystemExit(f"comdrive eval: {exc}") from None
    factories = {p: functools.partial(_checked_cycle, cycle_builder(p, checkpoint=checkpoint, options=options))
                 for p in diffusion}
    for factory in factories.values():
        factory()
    return factories


def _checked_cycle(build):
    """``build()``, a bad checkpoint or option as one line (picklable: a worker may call it)."""
    try:
        return build()
    except ValueError as exc:  # CheckpointError is a ValueError
        raise SystemExit(f"comdrive eval: {exc}") from None


def _evaluate(scenario: str, planner: str, seeds: list[int], style_factory, cycle_factory, pool,
              style: str | None) -> dict:
    """One planner on one scenario's seeds, with a progress bar; its report."""
    from tqdm import tqdm

    from services.eval.closed_loop import evaluate

    bar = tqdm(total=len(seeds), desc=f"{planner} on {scenario}", unit="ep", file=sys.stderr)

    def progress(seed: int, summary: dict) -> None:
        bar.update(1)
        bar.set_postfix(seed=seed, ok=summary["success"], v=f"{summary['mean_speed_mps']:.1f}")

    report = evaluate(scenario, planner, seeds, progress=progress, style_hook_factory=style_factory,
                      cycle_factory=cycle_factory, pool=pool)
    bar.close()
    if style:
        report["style_backend"] = style
    return report


def _print_eval(reports: list[dict], out: str | None, meta: dict) -> None:
    from services.common.table import table
    from services.eval.report import COMPARISON_COLUMNS, EVAL_COLUMNS, comparisons, interval_rows, write_reports

    print(table(*interval_rows(reports, EVAL_COLUMNS)))
    compared = comparisons(reports)  # each planner against the scenario's first, on the same seeds
    if compared:
        print("\nPaired differences on the same seeds (planner − vs), 95 % bootstrap intervals:")
        print(table(*interval_rows(compared, COMPARISON_COLUMNS)))
    if any("per_context" in r for r in reports):  # a road with parts (highway-commute)
        from services.eval.style_authority import context_rows, format_contexts

        print("\nPer part of the road (context), 95 % intervals:")
        print(format_contexts(context_rows(reports)))
    for r in reports:
        if r.get("switching"):
            s = r["switching"]
            print(f"{r['scenario']} {r['planner']}: {s['switches_per_30s']:.2f} style switches per 30 s; RMS jerk "
                  f"over the 2 s after a switch {s['after_switch_over_rest']:.2f}x the rest")
    if out:
        print(f"wrote {write_reports(reports, out, {**meta, 'comparisons': compared} if compared else meta)}")


# ------------------------------------------------------------------------------ open loop
def add_open_loop_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--planner", default="fts", help="fts | diffusion | diffusion-avg (comma-separated for several)")
    p.add_argument("--data", default="data/expert", help="dataset directory (a `comdrive collect` output)")
    p.add_argument("--stride", type=int, default=5, help="every K-th step of the test episodes")
    p.add_argument("--warmup-steps", type=int, default=None,
                   help="steps at an episode's start reported apart as cold start "
                        "(default: the oldest history offset, 10; 0 counts every sample)")
    p.add_argument("--out", help="write the JSON report here")
    p.add_argument("--checkpoint", default=None, help="diffusion checkpoint (default: the shipped one)")
    add_diffusion_arguments(p, history=False)  # each sample comes with the expert's history


def run_open_loop(args: argparse.Namespace) -> int:
    """Each planner of ``--planner a,b`` in turn, with a progress bar; prints the table, writes
    ``--out`` (one report, or ``{"runs": [...]}``); a bad input is one ``comdrive open-loop:`` line."""
    from services.common import provenance
    from services.eval.open_loop import WARMUP_STEPS, print_table
    from services.eval.report import write_reports

    meta = provenance.record(args.argv)
    if not args.data:
        raise SystemExit("comdrive open-loop: --data DIR is required (a `comdrive collect` output)")
    warmup = WARMUP_STEPS if args.warmup_steps is None else args.warmup_steps
    reports = [_open_loop(planner, args, warmup) for planner in args.planner.split(",")]
    print_table(reports)
    if args.out:
        print(f"wrote {write_reports(reports, args.out, meta)}")
    return 0


def _open_loop(planner: str, args: argparse.Namespace, warmup: int) -> dict:
    from tqdm import tqdm

    from services.eval.open_loop import OpenLoopError, run_open_loop as evaluate_open_loop
    from services.planner.diffusion.checkpoint import CheckpointError

    bars: list[tqdm] = []  # made on the first episode: an early error prints no empty bar

    def progress(done: int, total: int, samples: int) -> None:
        if not bars:
            bars.append(tqdm(total=total, desc=f"open loop {planner}", unit="ep", file=sys.stderr))
        bars[0].update(done - bars[0].n)
        bars[0].set_postfix(samples=samples)

    try:
        return evaluate_open_loop(planner, args.data, checkpoint=args.checkpoint, n_anchors=args.n_anchors,
                                  mode=args.sampler, stride=args.stride, progress=progress, warmup_steps=warmup,
                                  noise_scale=args.noise_scale, noise_per=args.noise_per, escapes=not args.no_escapes)
    except (OpenLoopError, CheckpointError) as exc:
        raise SystemExit(f"comdrive open-loop: {exc}") from None
    finally:
        for bar in bars:
            bar.close()


# ------------------------------------------------------------------------------ collect
def add_collect_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="data/expert", help="output directory")
    p.add_argument("--scenarios", help="comma-separated (default: all five)")
    p.add_argument("--train", type=int, default=80, help="train episodes per scenario (seeds 0-799; 0 skips the split)")
    p.add_argument("--val", type=int, default=10, help="val episodes per scenario (seeds 800-899; 0 skips)")
    p.add_argument("--test", type=int, default=10, help="test episodes per scenario (seeds 900-999; 0 skips)")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    add_executor_arguments(p)


def run_collect(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.common.table import table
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
        meta = collect(Path(args.out), scenarios, {"train": args.train, "val": args.val, "test": args.test},
                       workers=args.workers, progress=progress, executor=args.executor,
                       ray_address=args.ray_address)
    except ValueError as exc:
        raise SystemExit(f"comdrive collect: {exc}") from None
    for bar in bars.values():
        bar.close()
    rows = [{"split": k, **v} for k, v in meta["splits"].items()]
    print(table(rows, [("split", "split", "s"), ("episodes", "episodes", "d"), ("samples", "samples", "d")]))
    print(f"wrote {args.out}")
    return 0
