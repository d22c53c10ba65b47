"""`comdrive bench [bus|planner|style|all|soak|realtime|style-authority|set-speed] [--out FILE.json]`: benchmarks that print figures.

Every comparison (stack vs in-process, optimised vs eager) runs side by side in one run on
this machine; nothing here asserts a time.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from services.common import jsonio, provenance
from services.common.executors import add_executor_arguments

BENCHES = ("bus", "planner", "style", "all", "soak", "realtime", "style-authority", "set-speed", "sim", "episode-profile")  # from "soak" on: long, not in "all"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("which", choices=BENCHES, nargs="?", default="all")
    parser.add_argument("--out", help="write the figures as JSON")
    parser.add_argument("--messages", type=int, default=2000, help="bus hop messages per round")
    parser.add_argument("--rounds", type=int, default=2,
                        help="bus: rounds, each with a receiver process of its own taking the project's hop and "
                             "the raw zenoh baseline alternately")
    parser.add_argument("--rate-hz", type=float, default=200.0, help="bus: publishing rate of both")
    parser.add_argument("--hop-only", action="store_true", help="bus: skip the lockstep stack vs in-process run")
    parser.add_argument("--duration", type=float, default=30.0, help="sim seconds for stack vs in-process")
    parser.add_argument("--iters", type=int, default=300, help="planner: cycles per variant")
    parser.add_argument("--threads", type=int, default=1, help="planner: torch intra-op threads")
    parser.add_argument("--checkpoint", default=None,
                        help="planner: time this diffusion checkpoint (default: $COMDRIVE_CHECKPOINT or the "
                             "shipped one, else a random model)")
    parser.add_argument("--minutes", type=float, default=10.0, help="soak: wall minutes")
    parser.add_argument("--realtime", action="store_true", help="soak: sim in real-time mode")
    parser.add_argument("--planner", default=None, help="soak: override the stack's planner (e.g. diffusion)")
    parser.add_argument("--scenarios", default=None,
                        help="realtime, style-authority: comma-separated scenarios (default highway-4-2.0,highway-5-2.5); "
                             "sim: (default all)")
    parser.add_argument("--seeds", type=int, default=None,
                        help="episodes per scenario (realtime: default 3) or per regime (style-authority: "
                             "default 10), seeds from 1000")
    parser.add_argument("--no-viz", action="store_true", help="realtime: leave the viz out")
    parser.add_argument("--planners", default=None,
                        help="style-authority: comma-separated planners (default diffusion,fts); sim: (default expert); "
                             "episode-profile: one (default diffusion)")
    parser.add_argument("--regimes", default="base,aggressive,conservative",
                        help="style-authority: base, aggressive, conservative (forced extremes) or backend URLs "
                             "(the style stream on, e.g. mock://,oracle://)")
    parser.add_argument("--workers", type=int, default=1, help="style-authority: parallel episode processes")
    add_executor_arguments(parser, prefix="style-authority: ")
    parser.add_argument("--seed-start", type=int, default=None,
                        help="style-authority: the first seed (default 1000); set-speed: (default 2000)")


def run(args: argparse.Namespace) -> int:
    result: dict = provenance.record(getattr(args, "argv", None))
    if args.which not in ("sim", "episode-profile"):
        args.scenarios = args.scenarios or "highway-4-2.0,highway-5-2.5"
        args.planners = args.planners or "diffusion,fts"
    if args.which in ("bus", "all"):
        from services.bench.bus import print_report, run_bus_bench

        if args.rounds < 1 or args.messages < 10 or args.rate_hz <= 0:
            raise SystemExit("comdrive bench bus: --rounds >= 1, --messages >= 10 and --rate-hz > 0")
        bus = run_bus_bench(args.messages, args.duration, rounds=args.rounds, rate_hz=args.rate_hz,
                            stack=not args.hop_only)
        print_report(bus)
        result.update(bus)
    if args.which in ("planner", "all"):
        from services.bench.planner import print_report as print_planner, run_planner_bench

        if args.iters < 1 or args.threads < 1:
            raise SystemExit("comdrive bench planner: --iters and --threads must be >= 1")
        from services.planner.diffusion.checkpoint import CheckpointError

        try:
            planner = run_planner_bench(args.iters, threads=args.threads, checkpoint=args.checkpoint)
        except CheckpointError as exc:
            raise SystemExit(f"comdrive bench planner: {exc}") from None
        print_planner(planner)
        result.update(planner)
    if args.which in ("style", "all"):
        from services.bench.style import print_report as print_style, run_style_bench

        style = run_style_bench()
        print_style(style)
        result.update(style)
    if args.which == "soak":
        from services.bench.soak import print_report as print_soak, run_soak

        soak = run_soak(args.minutes, args.realtime, planner=args.planner)
        print_soak(soak)
        result["soak"] = soak
    if args.which == "realtime":
        from services.bench.realtime import print_report as print_rt, run_realtime_bench

        seeds = 3 if args.seeds is None else args.seeds
        if seeds < 1:
            raise SystemExit("comdrive bench realtime: --seeds must be >= 1")
        rt = run_realtime_bench(tuple(args.scenarios.split(",")), seeds=seeds, duration_s=args.duration,
                                no_viz=args.no_viz)
        print_rt(rt)
        result.update(rt)
    if args.which == "style-authority":
        from services.bench.style_authority import print_report as print_sa, run_style_authority

        result["style_authority"] = run_style_authority(
            args.planners.split(","), args.scenarios.split(","), args.regimes.split(","),
            10 if args.seeds is None else args.seeds, args.workers, 1000 if args.seed_start is None else args.seed_start,
            args.executor, args.ray_address)
        print_sa(result["style_authority"])
    if args.which == "sim":
        from tqdm import tqdm

        from services.bench.sim import print_report as print_sim, run_sim_bench
        from services.sim.scenarios import SCENARIOS, ScenarioError, get_scenario

        scenarios = list(SCENARIOS) if args.scenarios in (None, "all") else args.scenarios.split(",")
        seeds = 2 if args.seeds is None else args.seeds
        try:
            for name in scenarios:
                get_scenario(name)
        except ScenarioError as exc:
            raise SystemExit(f"comdrive bench sim: {exc}") from None
        if seeds < 1:
            raise SystemExit("comdrive bench sim: --seeds must be >= 1")
        planners = ["expert"] if args.planners is None else args.planners.split(",")
        for planner in planners:
            if planner not in ("expert", "fts", "diffusion"):
                raise SystemExit(f"comdrive bench sim: unknown planner {planner!r}; valid: expert, fts, diffusion")
        with tqdm(total=len(scenarios) * len(planners) * seeds, desc="sim bench", unit="ep") as bar:
            result.update(run_sim_bench(scenarios, seeds, planners, 1000 if args.seed_start is None else args.seed_start,
                                        progress=lambda *_: bar.update(1)))
        print_sim(result)
    if args.which == "episode-profile":
        from services.bench.sim import print_profile, profile_episode

        scenario = (args.scenarios or "highway-4-2.0").split(",")[0]
        planner = (args.planners or "diffusion").split(",")[0]
        seeds = 2 if args.seeds is None else args.seeds
        start = 1000 if args.seed_start is None else args.seed_start
        result.update(profile_episode(scenario, list(range(start, start + seeds)), planner))
        print_profile(result)
    if args.which == "set-speed":
        from services.bench.set_speed import print_report as print_ss, run_set_speed_bench

        result["set_speed"] = run_set_speed_bench(args.scenarios.split(","), 2 if args.seeds is None else args.seeds,
                                                  2000 if args.seed_start is None else args.seed_start)
        print_ss(result["set_speed"])
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        jsonio.write_atomic(args.out, result)  # strict JSON: a missing figure is null, never NaN
        print(f"wrote {args.out}")
    return 0
