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


def profile_episode(scenario: str, seeds: list[int], planner: str = "diffusion") -> dict:
    """CPU seconds of each part of ``planner``'s episodes on ``seeds``, in this process, one torch
    thread: the traffic step, the scene the sim builds, the proposer (its model among it), the
    scorer, the tracker, the rest of the planning cycle, the rest of the episode loop, and the
    summary's metrics."""
    import torch

    from services.eval import closed_loop
    from services.planner import core

    torch.set_num_threads(1)
    clock: dict[str, float] = {}

    def timed(fn, key):
        def call(*args, **kwargs):
            t0 = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                clock[key] = clock.get(key, 0.0) + time.process_time() - t0
        return call

    cycle = closed_loop.cycle_builder(planner)()
    model = getattr(cycle.proposer, "model", None)
    cycle.proposer.propose = timed(cycle.proposer.propose, "proposer")
    if model is not None:
        model.predict = timed(model.predict, "proposer_model")
    cycle.run = timed(cycle.run, "cycle")
    saved = core.score, core.track
    core.score, core.track = timed(core.score, "scorer"), timed(core.track, "tracker")

    def on_sim(sim) -> None:
        sim.env.step = timed(sim.env.step, "traffic")
        sim.step = timed(sim.step, "sim_step")

    steps = 0
    try:
        t0 = time.process_time()
        for seed in seeds:
            reference = closed_loop.run_episode(scenario, seed, "expert")
            t_episode = time.process_time()
            record = closed_loop.run_episode(scenario, seed, planner, cycle=cycle, on_sim=on_sim)
            clock["episode"] = clock.get("episode", 0.0) + time.process_time() - t_episode
            timed(closed_loop.summarise_episode, "metrics")(record, reference)
            steps += record.steps
        total = time.process_time() - t0
    finally:
        core.score, core.track = saved
    parts = {
        "traffic step": clock.get("traffic", 0.0),
        "scene": clock.get("sim_step", 0.0) - clock.get("traffic", 0.0),
        "proposer: model": clock.get("proposer_model", 0.0),
        "proposer: the rest": clock.get("proposer", 0.0) - clock.get("proposer_model", 0.0),
        "scorer": clock.get("scorer", 0.0),
        "tracker": clock.get("tracker", 0.0),
        "cycle: the rest": clock["cycle"] - clock.get("proposer", 0.0) - clock.get("scorer", 0.0)
        - clock.get("tracker", 0.0),
        "episode loop: the rest": clock["episode"] - clock.get("sim_step", 0.0) - clock["cycle"],
        "metrics": clock.get("metrics", 0.0),
    }
    episode = sum(parts.values())
    rows = [{"part": name, "cpu_s": s, "ms_per_step": 1000.0 * s / steps, "share": s / episode}
            for name, s in parts.items()]
    return {"episode_profile": {"scenario": scenario, "planner": planner, "seeds": seeds, "steps": steps,
                                "cpu_s": episode, "expert_reference_cpu_s": total - episode, "rows": rows}}


def print_profile(result: dict) -> None:
    prof = result["episode_profile"]
    print(f"\n{prof['planner']} on {prof['scenario']}, seeds {prof['seeds'][0]}-{prof['seeds'][-1]}: "
          f"{prof['cpu_s']:.1f} CPU s over {prof['steps']} steps (the expert's reference episodes: "
          f"{prof['expert_reference_cpu_s']:.1f} CPU s more)")
    print(table(prof["rows"], PROFILE_COLUMNS))


PROFILE_COLUMNS = [("part", "part", "s"), ("cpu_s", "CPU s", ".2f"), ("ms_per_step", "ms / step", ".2f"),
                   ("share", "share", ".1%")]
