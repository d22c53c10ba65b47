"""`comdrive bench set-speed`: does the diffusion model's planned speed follow its set-speed condition?

On held-out scenes (seeds from 2000, driven by the diffusion planner itself), the same features are
fed with a spread of ``set_speed`` values and the model's candidates' mean planned speed is
measured (same start noise for every value). A condition that steers the plan would move the mean
planned speed with the set speed; the report gives, per scene, the planned speed at each set speed
and the change over the whole spread.
"""

from __future__ import annotations

import numpy as np

SET_SPEEDS_MPS = (8.0, 12.0, 16.0, 20.0, 24.0, 28.0, 32.0)
STEPS = (15, 60, 110, 160, 210)


def run_set_speed_bench(scenarios: list[str], seeds: int, seed_start: int = 2000) -> dict:
    from services.planner.core import PlanningCycle, make_proposer
    from services.planner.diffusion.features import featurize
    from services.planner.scorer import mean_speed
    from services.sim.adapter import HighwaySim
    from services.sim.scenarios import get_scenario

    proposer = make_proposer("diffusion")
    cycle = PlanningCycle(proposer)
    rows = []
    for scenario in scenarios:
        for seed in range(seed_start, seed_start + seeds):
            sim = HighwaySim(get_scenario(scenario), seed)
            try:
                scene = sim.reset()
                cycle.reset()
                while not sim.done and scene.step <= max(STEPS):
                    if scene.step in STEPS:
                        history = proposer.history_for(scene)
                        planned = []
                        for v in SET_SPEEDS_MPS:
                            features = featurize(scene, history, proposer.spec, set_speed_mps=v)
                            plans = proposer.model.predict(features, n_anchors=proposer.n_anchors, mode=proposer.mode,
                                                           generator=proposer.generator(scene),
                                                           noise_scale=proposer.noise_scale)
                            planned.append(float(mean_speed(plans[0].numpy().astype(float)).mean()))
                        rows.append({"scenario": scenario, "seed": seed, "step": scene.step,
                                     "speed_mps": scene.ego.speed_mps, "planned_mps": planned,
                                     "spread_mps": planned[-1] - planned[0]})
                    scene = sim.step(cycle.run(scene).control)
            finally:
                sim.close()
    spreads = np.array([r["spread_mps"] for r in rows])
    return {"set_speeds_mps": list(SET_SPEEDS_MPS), "rows": rows,
            "spread_mps": {"min": float(spreads.min()), "median": float(np.median(spreads)),
                           "max": float(spreads.max())} if len(rows) else {}}


def print_report(result: dict) -> None:
    head = " ".join(f"{v:5.0f}" for v in result["set_speeds_mps"])
    print(f"mean planned speed (m/s) at set speed {head}")
    for r in result["rows"]:
        print(f"{r['scenario']:>14} seed {r['seed']} step {r['step']:3d} v={r['speed_mps']:5.1f}:"
              + "".join(f" {p:5.1f}" for p in r["planned_mps"]))
    s = result["spread_mps"]
    if s:
        print(f"change of the planned speed from {result['set_speeds_mps'][0]:g} to {result['set_speeds_mps'][-1]:g} "
              f"m/s of set speed: min {s['min']:.2f}, median {s['median']:.2f}, max {s['max']:.2f} m/s")
