"""Planner network benchmark: ``python -m services.planner.diffusion.bench [--iters N]``.

Times one planning cycle of the network alone (features in, candidates out; no scoring, no
tracking) for DDIM-10 × 8 and truncated-2 × 8 on the fast path, and the same two on the eager
reference path, interleaved in one run so that all see the same machine load. Reports wall-clock
p50/p99 and CPU-time p50 per cycle (on a shared machine the wall clock also counts time spent
waiting for a core; the load average before and after is printed alongside), plus featurize().
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from collections.abc import Callable

import numpy as np
import torch

from services.common.messages import AgentState, EgoState, LaneGeometry, SceneState
from services.planner.diffusion.features import HistoryPlan, featurize
from services.planner.diffusion.policy import DiffusionPlanner

log = logging.getLogger(__name__)


def demo_scene(n_agents: int = 10, n_lanes: int = 4, step: int = 0) -> SceneState:
    """A straight 4-lane highway with traffic around the ego (for benchmarks and examples)."""
    width = 4.0
    rng = np.random.default_rng(step)
    lanes = [
        LaneGeometry(id=f"0>1#{i}", centerline=[(x, i * width) for x in (0.0, 250.0, 500.0, 1000.0)],
                     width_m=width, speed_limit_mps=30.0)
        for i in range(n_lanes)
    ]
    ego = EgoState(x_m=200.0 + step, y_m=width + 0.3, heading_rad=0.02, speed_mps=25.0,
                   accel_mps2=0.2, yaw_rate_radps=0.01)
    agents = [
        AgentState(id=i, x_m=float(200 + rng.uniform(-60, 60)), y_m=float(width * rng.integers(0, n_lanes)),
                   heading_rad=0.0, speed_mps=float(rng.uniform(20, 30)), vx_mps=25.0, vy_mps=0.0)
        for i in range(n_agents)
    ]
    return SceneState(scenario="highway-v0", seed=0, step=step, sim_time_s=step * 0.1, dt_s=0.1,
                      ego=ego, agents=agents, lanes=lanes, ego_lane=1, target_x_m=600.0,
                      target_y_m=width, speed_min_mps=20.0, speed_max_mps=30.0, lane_index=1,
                      lane_count=n_lanes)


def _demo_history(scene: SceneState) -> list[HistoryPlan]:
    plan = np.stack([np.arange(1, 7) * 0.5 * scene.ego.speed_mps, np.zeros(6)], axis=1)
    ego = scene.ego
    return [HistoryPlan(plan, (ego.x_m - 2.5 * k, ego.y_m, ego.heading_rad), scene.sim_time_s - 0.1 * k)
            for k in (1, 2)]


def _stats(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "mean_ms": float(a.mean())}


def run_planner_bench(n_iters: int = 200, threads: int = 1, warmup: int = 10,
                      model: DiffusionPlanner | None = None, seed: int = 0,
                      verbose: bool = True) -> dict[str, dict[str, float]]:
    """Time the planner network; returns {case: {p50_ms, p99_ms, mean_ms, cpu_p50_ms}} + "meta".

    ``model``: a trained planner (e.g. ``load_checkpoint(path)``); default a freshly initialised
    one with anchors fitted on synthetic plans (timing does not depend on the weights).
    """
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        if model is None:
            torch.manual_seed(seed)
            model = DiffusionPlanner().eval()
            rng = np.random.default_rng(seed)
            speeds = rng.uniform(15, 30, size=(256, 1, 1))
            plans = np.concatenate([speeds * np.arange(1, 7)[None, :, None] * 0.5,
                                    rng.normal(0, 1, size=(256, 6, 1))], axis=-1)
            model.fit_anchors(plans)
        model.eval()
        scene = demo_scene()
        history = _demo_history(scene)
        spec = model.config.feature_spec()
        cond = featurize(scene, history, spec)
        n_a = model.config.n_anchors
        gen = torch.Generator().manual_seed(seed)
        ddim = f"ddim{model.config.ddim_steps}x{n_a}"
        trunc = f"truncated{model.config.truncated_steps}x{n_a}"
        cases: dict[str, Callable[[], object]] = {
            "featurize": lambda: featurize(scene, history, spec),
            f"{ddim} fast": lambda: model.predict(cond, mode="ddim", generator=gen),
            f"{trunc} fast": lambda: model.predict(cond, mode="truncated", generator=gen),
            f"{ddim} eager reference":
                lambda: model.predict_eager_reference(cond, mode="ddim", generator=gen),
            f"{trunc} eager reference":
                lambda: model.predict_eager_reference(cond, mode="truncated", generator=gen),
        }
        for fn in cases.values():
            for _ in range(warmup):
                fn()
        load_before = os.getloadavg()
        wall: dict[str, list[float]] = {k: [] for k in cases}
        cpu: dict[str, list[float]] = {k: [] for k in cases}
        for _ in range(n_iters):  # interleaved: every case sees the same load
            for name, fn in cases.items():
                c0, w0 = time.process_time(), time.perf_counter()
                fn()
                wall[name].append(time.perf_counter() - w0)
                cpu[name].append(time.process_time() - c0)
        load_after = os.getloadavg()
        results: dict[str, dict[str, float]] = {}
        for name in cases:
            results[name] = {**_stats(wall[name]), "cpu_p50_ms": _stats(cpu[name])["p50_ms"]}
        results["meta"] = {
            "iters": float(n_iters), "threads": float(threads),
            "loadavg_before": float(load_before[0]), "loadavg_after": float(load_after[0]),
            "params": float(sum(p.numel() for p in model.parameters())),
        }
    finally:
        torch.set_num_threads(prev_threads)
    if verbose:
        print(format_results(results))
    return results


def format_results(results: dict[str, dict[str, float]]) -> str:
    meta = results["meta"]
    lines = [
        f"planner network bench: {int(meta['iters'])} iters, {int(meta['threads'])} thread(s), "
        f"{meta['params'] / 1e6:.2f} M params, load avg {meta['loadavg_before']:.2f} -> "
        f"{meta['loadavg_after']:.2f}",
        f"{'case':<34} {'p50 ms':>8} {'p99 ms':>8} {'mean ms':>8} {'cpu p50':>8}",
    ]
    for name, r in results.items():
        if name == "meta":
            continue
        lines.append(f"{name:<34} {r['p50_ms']:8.2f} {r['p99_ms']:8.2f} {r['mean_ms']:8.2f} "
                     f"{r['cpu_p50_ms']:8.2f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iters", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--checkpoint", default=None, help="time a trained checkpoint instead")
    args = parser.parse_args(argv)
    model = None
    if args.checkpoint:
        from services.planner.diffusion.checkpoint import load_checkpoint

        model = load_checkpoint(args.checkpoint)
    run_planner_bench(args.iters, threads=args.threads, model=model)


if __name__ == "__main__":
    main()
