"""`comdrive bench sim`: steps per second of highway-env's own traffic step and of ours.

For each scenario, planner (default the expert: highway-env's IDM/MOBIL drives the ego) and seed
the same episode plays twice in this process, highway-env's own code first, then
:mod:`services.sim.traffic`. Two times are taken per step: the **traffic step**
(highway-env's ``env.step``: every vehicle acts, moves and is checked for collisions) and the
whole **sim step** (:meth:`HighwaySim.step`, which adds the scene the planner reads). Every
vehicle's position, speed, heading, lane and crash flag is compared after each step, so the
report also says whether the two runs were identical. Times are the process's CPU time, so other
work on the machine weighs on them less than on wall time; nothing here asserts a time, and the
ratios come from one run on one machine (``machine.loadavg`` is recorded).
"""

from __future__ import annotations

import time

from services.common.table import table

SEED_START = 1000


def _vehicle_states(sim) -> list[tuple]:
    road = sim.unwrapped.road
    return [(tuple(v.position), v.speed, v.heading, v.lane_index, v.crashed) for v in road.vehicles]


def time_episode(scenario: str, seed: int, planner: str, reference: bool) -> dict:
    """One episode of ``planner`` (``closed_loop.run_episode``): the CPU seconds of its traffic
    steps and of its sim steps, its steps, and every vehicle's state after every step."""
    from services.eval.closed_loop import run_episode

    clock = {"traffic_s": 0.0, "sim_s": 0.0}
    sims, states = [], []

    def timed(fn, key):
        def call(*args):
            t0 = time.process_time()
            out = fn(*args)
            clock[key] += time.process_time() - t0
            return out
        return call

    def on_sim(sim) -> None:
        sims.append(sim)
        sim.env.step = timed(sim.env.step, "traffic_s")
        sim.step = timed(sim.step, "sim_s")

    record = run_episode(scenario, seed, planner, reference_sim=reference, on_sim=on_sim,
                         on_step=lambda _scene: states.append(_vehicle_states(sims[0])))
    return {"steps": record.steps, **clock, "states": states}


def run_sim_bench(scenarios: list[str], seeds: int, planners: list[str] = ("expert",), seed_start: int = SEED_START,
                  progress=None) -> dict:
    """Reference and fast traffic step on ``seeds`` episodes of each planner on each scenario,
    the reference first for each seed."""
    rows = []
    for scenario in scenarios:
        for planner in planners:
            totals = {True: [0, 0.0, 0.0], False: [0, 0.0, 0.0]}
            identical = 0
            for seed in range(seed_start, seed_start + seeds):
                ref = time_episode(scenario, seed, planner, reference=True)
                fast = time_episode(scenario, seed, planner, reference=False)
                identical += ref["states"] == fast["states"]
                for key, run in ((True, ref), (False, fast)):
                    totals[key][0] += run["steps"]
                    totals[key][1] += run["traffic_s"]
                    totals[key][2] += run["sim_s"]
                if progress is not None:
                    progress(scenario, seed)
            (ref_steps, ref_traffic, ref_sim), (steps, traffic, sim) = totals[True], totals[False]
            rows.append({
                "scenario": scenario,
                "planner": planner,
                "episodes": seeds,
                "steps": steps,
                "identical_episodes": identical,
                "reference_traffic_steps_per_s": ref_steps / ref_traffic,
                "traffic_steps_per_s": steps / traffic,
                "traffic_speedup": (steps / traffic) / (ref_steps / ref_traffic),
                "reference_sim_steps_per_s": ref_steps / ref_sim,
                "sim_steps_per_s": steps / sim,
                "sim_speedup": (steps / sim) / (ref_steps / ref_sim),
            })
    return {"sim": {"seeds": list(range(seed_start, seed_start + seeds)), "planners": list(planners), "rows": rows}}


COLUMNS = [
    ("scenario", "scenario", "s"),
    ("planner", "planner", "s"),
    ("episodes", "episodes", "d"),
    ("steps", "steps", "d"),
    ("identical_episodes", "identical", "d"),
    ("reference_traffic_steps_per_s", "traffic ref /cpu-s", ".0f"),
    ("traffic_steps_per_s", "traffic ours /cpu-s", ".0f"),
    ("traffic_speedup", "x", ".2f"),
    ("reference_sim_steps_per_s", "sim step ref /cpu-s", ".0f"),
    ("sim_steps_per_s", "sim step ours /cpu-s", ".0f"),
    ("sim_speedup", "x", ".2f"),
]


def print_report(result: dict) -> None:
    sim = result["sim"]
    print(f"\nTraffic step, highway-env's own vs ours (seeds {sim['seeds'][0]}-{sim['seeds'][-1]}; 'identical': "
          "episodes whose every vehicle's position, speed, heading, lane and crash matched after every step)")
    print(table(sim["rows"], COLUMNS))
