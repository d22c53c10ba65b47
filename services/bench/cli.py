"""`comdrive bench NAME [flags] [--out FILE.json]`: benchmarks that print figures.

Each bench has its own parser, flags and defaults (``comdrive bench NAME --help``); a bare
``comdrive bench`` runs ``all`` (bus, planner and style). Every comparison (stack vs in-process,
optimised vs eager) runs side by side in one run on this machine; nothing here asserts a time.
A bench's module is imported when that bench runs.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

#: The scenarios of the benches that compare regimes or modes on a few scenarios.
TWO_SCENARIOS = "highway-4-2.0,highway-5-2.5"


@dataclass(frozen=True)
class Bench:
    """One bench: its help line, the flags it takes and what runs it (the figures to merge
    into the result)."""

    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], dict]


class _Defaults(argparse.HelpFormatter):
    """Help that ends each flag's line with its default, where it has one worth showing."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS) or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


def _positive(flag: str, value: float, bench: str) -> None:
    if value < 1:
        raise SystemExit(f"comdrive bench {bench}: {flag} must be >= 1, got {value}")


# ------------------------------------------------------------------------------ bus, planner, style
def _add_bus(p: argparse.ArgumentParser) -> None:
    p.add_argument("--messages", type=int, default=2000, help="hop messages per round")
    p.add_argument("--rounds", type=int, default=2,
                   help="rounds, each with a receiver process of its own taking the project's hop and "
                        "the raw zenoh baseline alternately")
    p.add_argument("--rate-hz", type=float, default=200.0, help="publishing rate of both")
    p.add_argument("--hop-only", action="store_true", help="skip the lockstep stack vs in-process run")
    p.add_argument("--duration", type=float, default=30.0, help="sim seconds for stack vs in-process")


def _run_bus(args: argparse.Namespace) -> dict:
    from services.bench.bus import print_report, run_bus_bench

    if args.rounds < 1 or args.messages < 10 or args.rate_hz <= 0:
        raise SystemExit("comdrive bench bus: --rounds >= 1, --messages >= 10 and --rate-hz > 0")
    bus = run_bus_bench(args.messages, args.duration, rounds=args.rounds, rate_hz=args.rate_hz,
                        stack=not args.hop_only)
    print_report(bus)
    return bus


def _add_planner(p: argparse.ArgumentParser) -> None:
    p.add_argument("--iters", type=int, default=300, help="cycles per variant")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--checkpoint", default=None,
                   help="time this diffusion checkpoint (default: $COMDRIVE_CHECKPOINT or the shipped one, "
                        "else a random model)")


def _run_planner(args: argparse.Namespace) -> dict:
    from services.bench.planner import print_report, run_planner_bench
    from services.planner.diffusion.checkpoint import CheckpointError

    if args.iters < 1 or args.threads < 1:
        raise SystemExit("comdrive bench planner: --iters and --threads must be >= 1")
    try:
        planner = run_planner_bench(args.iters, threads=args.threads, checkpoint=args.checkpoint)
    except CheckpointError as exc:
        raise SystemExit(f"comdrive bench planner: {exc}") from None
    print_report(planner)
    return planner


def _run_style(_args: argparse.Namespace) -> dict:
    from services.bench.style import print_report, run_style_bench

    style = run_style_bench()
    print_report(style)
    return style


def _add_all(p: argparse.ArgumentParser) -> None:
    _add_bus(p)
    _add_planner(p)


def _run_all(args: argparse.Namespace) -> dict:
    return {**_run_bus(args), **_run_planner(args), **_run_style(args)}


# ------------------------------------------------------------------------------ the long benches
def _add_soak(p: argparse.ArgumentParser) -> None:
    from services.bench.soak import EPISODE_S

    p.add_argument("--minutes", type=float, default=10.0, help="wall minutes")
    p.add_argument("--realtime", action="store_true", help="sim and style on the wall clock")
    p.add_argument("--planner", default=None, help="override the stack's planner (e.g. diffusion)")
    p.add_argument("--sample-s", type=float, default=10.0, help="seconds between samples")
    p.add_argument("--episode-s", type=float, default=EPISODE_S, help="sim seconds per episode")
    p.add_argument("--no-viz", action="store_true", help="leave the viz service out")
    p.add_argument("--stack", default=None, help="stack file (default: deploy/stack.toml)")
    p.add_argument("--run-dir", default=None, help="logs and summary (default: a temporary dir)")


def _run_soak(args: argparse.Namespace) -> dict:
    from services.bench.soak import print_report, run_soak

    try:
        soak = run_soak(args.minutes, args.realtime, sample_s=args.sample_s, episode_s=args.episode_s,
                        no_viz=args.no_viz, stack=args.stack, run_dir=args.run_dir, planner=args.planner)
    except (ValueError, RuntimeError) as exc:
        raise SystemExit(f"comdrive bench soak: {exc}") from None
    print_report(soak)
    return {"soak": soak}


def _add_realtime(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenarios", default=TWO_SCENARIOS, help="comma-separated scenarios")
    p.add_argument("--seeds", type=int, default=3, help="episodes per scenario, seeds from 1000")
    p.add_argument("--duration", type=float, default=30.0, help="sim seconds per episode")
    p.add_argument("--no-viz", action="store_true", help="leave the viz out")


def _run_realtime(args: argparse.Namespace) -> dict:
    from services.bench.realtime_lockstep import print_report, run_realtime_bench

    _positive("--seeds", args.seeds, "realtime")
    result = run_realtime_bench(tuple(args.scenarios.split(",")), seeds=args.seeds, duration_s=args.duration,
                                no_viz=args.no_viz)
    print_report(result)
    return result


def _add_authority(p: argparse.ArgumentParser) -> None:
    from services.common.executors import add_executor_arguments

    p.add_argument("--planners", default="diffusion,fts", help="comma-separated planners")
    p.add_argument("--scenarios", default=TWO_SCENARIOS, help="comma-separated scenarios")
    p.add_argument("--regimes", default="base,aggressive,conservative",
                   help="base, aggressive, conservative (forced extremes) or backend URLs "
                        "(the style stream on, e.g. mock://,oracle://)")
    p.add_argument("--seeds", type=int, default=10, help="episodes per regime")
    p.add_argument("--seed-start", type=int, default=1000, help="the first seed")
    p.add_argument("--workers", type=int, default=1, help="parallel episode processes")
    p.add_argument("--switch-after", type=int, default=None,
                   help="the stream regimes' answers in a row before a bolder switch (default: the style service's)")
    p.add_argument("--min-dwell-s", type=float, default=None,
                   help="the stream regimes' dwell in s before a style may be left (default: the style service's)")
    add_executor_arguments(p)


def _run_authority(args: argparse.Namespace) -> dict:
    from services.bench.authority import print_report, run_style_authority

    from services.style.stream import steadiness

    try:
        stream_options = steadiness(args.switch_after, args.min_dwell_s)
    except ValueError as err:
        raise SystemExit(f"comdrive bench style-authority: {err}") from None
    authority = run_style_authority(args.planners.split(","), args.scenarios.split(","), args.regimes.split(","),
                                    args.seeds, args.workers, args.seed_start, args.executor, args.ray_address,
                                    stream_options=stream_options)
    print_report(authority)
    return {"style_authority": authority}


def _add_set_speed(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenarios", default=TWO_SCENARIOS, help="comma-separated scenarios")
    p.add_argument("--seeds", type=int, default=2, help="episodes per scenario")
    p.add_argument("--seed-start", type=int, default=2000, help="the first seed")


def _run_set_speed(args: argparse.Namespace) -> dict:
    from services.bench.set_speed import print_report, run_set_speed_bench

    set_speed = run_set_speed_bench(args.scenarios.split(","), args.seeds, args.seed_start)
    print_report(set_speed)
    return {"set_speed": set_speed}


def _scenarios(value: str, bench: str) -> list[str]:
    """``--scenarios``: the benchmark scenarios for 'all', else the named ones, each known."""
    from services.sim.scenarios import BENCHMARK_SCENARIOS, ScenarioError, get_scenario

    scenarios = list(BENCHMARK_SCENARIOS) if value == "all" else value.split(",")
    try:
        for name in scenarios:
            get_scenario(name)
    except ScenarioError as exc:
        raise SystemExit(f"comdrive bench {bench}: {exc}") from None
    return scenarios


def _add_sim(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenarios", default="all", help="comma-separated scenarios, or 'all'")
    p.add_argument("--planners", default="expert", help="comma-separated: expert, fts, diffusion")
    p.add_argument("--seeds", type=int, default=2, help="episodes per scenario and planner")
    p.add_argument("--seed-start", type=int, default=1000, help="the first seed")


def _run_sim(args: argparse.Namespace) -> dict:
    from tqdm import tqdm

    from services.bench.sim import print_report, run_sim_bench

    scenarios = _scenarios(args.scenarios, "sim")
    _positive("--seeds", args.seeds, "sim")
    planners = args.planners.split(",")
    for planner in planners:
        if planner not in ("expert", "fts", "diffusion"):
            raise SystemExit(f"comdrive bench sim: unknown planner {planner!r}; valid: expert, fts, diffusion")
    with tqdm(total=len(scenarios) * len(planners) * args.seeds, desc="sim bench", unit="ep") as bar:
        figures = run_sim_bench(scenarios, args.seeds, planners, args.seed_start, progress=lambda *_: bar.update(1))
    print_report(figures)
    return figures


def _add_profile(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenarios", default="highway-4-2.0", help="the scenario (the first, if several)")
    p.add_argument("--planners", default="diffusion", help="the planner (the first, if several)")
    p.add_argument("--seeds", type=int, default=2, help="episodes")
    p.add_argument("--seed-start", type=int, default=1000, help="the first seed")


def _run_profile(args: argparse.Namespace) -> dict:
    from services.bench.sim import print_profile, profile_episode

    seeds = list(range(args.seed_start, args.seed_start + args.seeds))
    profile = profile_episode(args.scenarios.split(",")[0], seeds, args.planners.split(",")[0])
    print_profile(profile)
    return profile


def _add_fallbacks(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenarios", default="all", help="comma-separated scenarios, or 'all'")
    p.add_argument("--seeds", type=int, default=10, help="diffusion episodes per scenario")
    p.add_argument("--seed-start", type=int, default=1000, help="the first seed")
    p.add_argument("--workers", type=int, default=1, help="worker processes (one torch thread each)")


def _run_fallbacks(args: argparse.Namespace) -> dict:
    from tqdm import tqdm

    from services.bench.fallbacks import print_report, run_fallback_bench
    from services.eval.closed_loop import episode_executor

    scenarios = _scenarios(args.scenarios, "fallbacks")
    _positive("--seeds", args.seeds, "fallbacks")
    _positive("--workers", args.workers, "fallbacks")
    pool = episode_executor(args.workers)
    try:
        with tqdm(total=len(scenarios) * args.seeds, desc="fallbacks", unit="ep") as bar:
            figures = run_fallback_bench(scenarios, args.seeds, args.seed_start, pool, progress=lambda: bar.update(1))
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    print_report(figures)
    return figures


#: name -> bench; from "soak" on: long, not in "all"
BENCHES: dict[str, Bench] = {
    "bus": Bench("bus hop against raw zenoh; the lockstep stack against in-process", _add_bus, _run_bus),
    "planner": Bench("planning cycle per variant, optimised against eager", _add_planner, _run_planner),
    "style": Bench("style stream: prompt, backend and validation per tick (mock://)", lambda _p: None, _run_style),
    "all": Bench("bus, planner and style, one after the other", _add_all, _run_all),
    "soak": Bench("the whole stack for wall minutes: memory and file descriptors per service", _add_soak, _run_soak),
    "realtime": Bench("the stack in real time against the same seeds in lockstep (diffusion planner)",
                      _add_realtime, _run_realtime),
    "style-authority": Bench("the same seeds under each style regime, side by side", _add_authority, _run_authority),
    "set-speed": Bench("whether the model's planned speed follows its set-speed condition", _add_set_speed,
                       _run_set_speed),
    "sim": Bench("highway-env's own traffic step against ours: speed and whether every state matched",
                 _add_sim, _run_sim),
    "episode-profile": Bench("CPU time of each part of an episode", _add_profile, _run_profile),
    "fallbacks": Bench("where and why the diffusion planner drives without a learned plan", _add_fallbacks,
                       _run_fallbacks),
}
#: what a bare `comdrive bench` runs
DEFAULT_BENCH = "all"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    benches = parser.add_subparsers(dest="which", metavar="NAME", required=True,
                                    help=f"one of {', '.join(BENCHES)} (default: {DEFAULT_BENCH})")
    for name, bench in BENCHES.items():
        p = benches.add_parser(name, help=bench.help, description=f"comdrive bench {name}: {bench.help}",
                               formatter_class=_Defaults)
        bench.add_arguments(p)
        p.add_argument("--out", default=None, help="write the figures as JSON")


def run(args: argparse.Namespace) -> int:
    from services.common import jsonio, provenance

    result: dict = provenance.record(getattr(args, "argv", None))
    result.update(BENCHES[args.which].run(args))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        jsonio.write_atomic(args.out, result)  # strict JSON: a missing figure is null, never NaN
        print(f"wrote {args.out}")
    return 0
