"""`comdrive bench realtime`: does the stack keep 10 Hz with the diffusion planner?

For each scenario, the same seeds run twice:

1. **real time**: `comdrive up --mode realtime --planner diffusion` with the whole stack of the
   stack file (style with the mock backend, viz), ``--episodes N`` from the first seed; the figures
   come from its summary: deadline misses, control age (scene published → its control received,
   at the sim) and plan age (how old the plan each control followed was) p50 / p99, stale-plan
   controls, the planner's cycle inside the stack, the samplers its plans used, mean speed and
   success;
2. **lockstep, in-process** (``closed_loop.evaluate``, which a lockstep stack reproduces exactly),
   with the mock style stream in-process, one episode after the other and nothing else of ours
   running: mean speed and success of the same seeds, and the planner cycle in isolation.

The report puts them side by side per scenario: speed ratio real time / lockstep, success of
each, cycle in the stack vs in isolation. Nothing here asserts; a loaded machine gives other
figures (``machine.loadavg`` is recorded at the start and the end).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SCENARIOS = ("highway-4-2.0", "highway-5-2.5")


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _loadavg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def realtime_run(scenario: str, seeds: list[int], duration_s: float, run_dir: Path,
                 planner: str = "diffusion", stack: str | None = None, no_viz: bool = False) -> dict:
    """`comdrive up --mode realtime` on ``seeds`` (consecutive); its summary JSON."""
    summary = run_dir / "summary.json"
    argv = [sys.executable, "-m", "services.cli", "up", "--mode", "realtime", "--planner", planner,
            "--scenario", scenario, "--seed", str(seeds[0]), "--episodes", str(len(seeds)),
            "--duration", str(duration_s), "--no-reference", "--vehicle", "benchrt",
            "--zenoh-listen", _free_endpoint(), "--run-dir", str(run_dir), "--summary", str(summary)]
    if stack:
        argv += ["--stack", stack]
    if no_viz:
        argv.append("--no-viz")
    timeout = 120.0 + len(seeds) * (duration_s + 60.0)
    proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0 or not summary.is_file():
        raise RuntimeError(f"real-time run failed ({proc.returncode}): {proc.stderr[-800:]} (logs: {run_dir})")
    return json.loads(summary.read_text())


def lockstep_run(scenario: str, seeds: list[int], duration_s: float, planner: str = "diffusion") -> dict:
    """The same seeds in-process (lockstep), the style stream with the mock backend in-process,
    one episode after the other; aggregated like `comdrive eval` (no expert reference)."""
    from services.eval.closed_loop import aggregate, cycle_builder, run_episode, summarise_episode
    from services.eval.style_hook import InProcessStyle
    from services.sim.scenarios import get_scenario

    preset = get_scenario(scenario, duration=duration_s)
    cycle = cycle_builder(planner)()
    episodes, latencies = [], []
    for seed in seeds:
        record = run_episode(preset, seed, planner, cycle=cycle, style_hook=InProcessStyle("mock://"))
        episodes.append(summarise_episode(record, None))
        latencies.extend(record.latencies_ms)
    return aggregate(scenario, planner, episodes, latencies)


def compare(scenario: str, rt: dict, ls: dict) -> dict:
    """One scenario's figures, real time next to lockstep."""
    speed_rt, speed_ls = rt["mean_speed_mps"], ls["mean_speed_mps"]
    rt_eps = {e["seed"]: e for e in rt["per_episode"]}
    per_seed = [{"seed": e["seed"], "speed_realtime_mps": rt_eps[e["seed"]]["mean_speed_mps"] if e["seed"] in rt_eps else None,
                 "speed_lockstep_mps": e["mean_speed_mps"],
                 "success_realtime": rt_eps[e["seed"]]["success"] if e["seed"] in rt_eps else None,
                 "success_lockstep": e["success"],
                 "deadline_misses": rt_eps.get(e["seed"], {}).get("deadline_misses")}
                for e in ls["per_episode"]]
    return {
        "scenario": scenario,
        "episodes": rt["episodes"],
        "steps": sum(e["steps"] for e in rt["per_episode"]),
        "deadline_misses": rt["deadline_misses"],
        "stale_plans": rt.get("stale_plans"),
        "control_age_ms": rt.get("control_age_ms"),
        "plan_age_s": rt.get("plan_age_s"),
        "samplers": rt.get("samplers"),
        "cycle_stack_ms": rt["planner_latency_ms"],
        "cycle_isolation_ms": ls["planner_latency_ms"],
        "speed_realtime_mps": speed_rt,
        "speed_lockstep_mps": speed_ls,
        "speed_ratio": speed_rt / speed_ls if speed_ls else None,
        "success_realtime": rt["success_rate"],
        "success_lockstep": ls["success_rate"],
        "per_seed": per_seed,
    }


def run_realtime_bench(scenarios=SCENARIOS, seeds: int = 3, seed_start: int = 1000, duration_s: float = 30.0,
                       stack: str | None = None, no_viz: bool = False, run_dir: str | None = None) -> dict:
    seed_list = list(range(seed_start, seed_start + seeds))
    root = Path(run_dir) if run_dir else Path(tempfile.mkdtemp(prefix="comdrive-bench-realtime-"))
    out: dict = {"realtime_bench": [], "realtime_seeds": seed_list, "realtime_run_dir": str(root),
                 "loadavg_start": _loadavg()}
    for scenario in scenarios:
        t0 = time.monotonic()
        rt = realtime_run(scenario, seed_list, duration_s, root / scenario, stack=stack, no_viz=no_viz)
        t1 = time.monotonic()
        load_rt = _loadavg()
        ls = lockstep_run(scenario, seed_list, duration_s)
        row = compare(scenario, rt, ls)
        row.update({"wall_realtime_s": round(t1 - t0, 1), "wall_lockstep_s": round(time.monotonic() - t1, 1),
                    "loadavg_after_realtime": load_rt, "loadavg_after_lockstep": _loadavg()})
        out["realtime_bench"].append(row)
    out["loadavg_end"] = _loadavg()
    return out


def _p(d: dict | None, key: str, scale: float = 1.0) -> str:
    if not d or d.get(key) is None:
        return "-"
    return f"{d[key] * scale:.1f}"


def print_report(result: dict) -> None:
    from services.common.table import table

    print(f"real-time benchmark: diffusion planner, seeds {result['realtime_seeds']}, "
          f"load average at start {result['loadavg_start']}, at end {result['loadavg_end']}")
    rows = []
    for r in result["realtime_bench"]:
        rows.append({
            "scenario": r["scenario"], "steps": r["steps"], "misses": r["deadline_misses"],
            "stale": r["stale_plans"],
            "ctl": f"{_p(r['control_age_ms'], 'p50')} / {_p(r['control_age_ms'], 'p99')}",
            "plan": f"{_p(r['plan_age_s'], 'p50', 1000)} / {_p(r['plan_age_s'], 'p99', 1000)}",
            "cyc_stack": f"{_p(r['cycle_stack_ms'], 'p50')} / {_p(r['cycle_stack_ms'], 'p99')}",
            "cyc_iso": f"{_p(r['cycle_isolation_ms'], 'p50')} / {_p(r['cycle_isolation_ms'], 'p99')}",
            "v_rt": r["speed_realtime_mps"], "v_ls": r["speed_lockstep_mps"], "ratio": r["speed_ratio"],
            "ok_rt": r["success_realtime"], "ok_ls": r["success_lockstep"],
            "samplers": ", ".join(f"{k} {v}" for k, v in sorted((r["samplers"] or {}).items())),
        })
    print(table(rows, [
        ("scenario", "scenario", "s"), ("steps", "steps", "d"), ("misses", "misses", "d"),
        ("stale", "stale", "d"), ("ctl", "control age ms p50/p99", "s"), ("plan", "plan age ms p50/p99", "s"),
        ("cyc_stack", "cycle stack ms", "s"), ("cyc_iso", "cycle isolated ms", "s"),
        ("v_rt", "v rt", ".2f"), ("v_ls", "v lockstep", ".2f"), ("ratio", "v ratio", ".3f"),
        ("ok_rt", "success rt", ".2f"), ("ok_ls", "success ls", ".2f"), ("samplers", "plans per sampler", "s"),
    ]))
    for r in result["realtime_bench"]:
        seeds = "  ".join(f"{s['seed']}: {s['speed_realtime_mps']:.2f} vs {s['speed_lockstep_mps']:.2f} m/s"
                          f"{'' if s['success_realtime'] == s['success_lockstep'] else ' (success differs)'}"
                          for s in r["per_seed"] if s["speed_realtime_mps"] is not None)
        print(f"  {r['scenario']} per seed (real time vs lockstep): {seeds}")
