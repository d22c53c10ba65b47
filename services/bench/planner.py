"""``comdrive bench planner [--iters N] [--threads N] [--checkpoint FILE]``: planner latency on
recorded real scenes, the whole planning cycle and its parts (the one planner benchmark).

One cycle = ``PlanningCycle.run``: featurize + network + DATS scoring + tracking, the same code
the planner service runs at 10 Hz. The scenes come from a short expert rollout of
``SCENARIO`` at ``SEED`` (an evaluation seed), replayed in order (history builds up as in a
real episode; the cycles are reset when the replay wraps around). Variants, interleaved in
one run so that all share the machine's load (the order rotates every iteration):

* ``ddim10``           DDIM-10 × 8 candidates, fast path (``DiffusionPlanner.predict``)
* ``truncated2``       truncated 2 steps × 8 from noised k-means anchors, fast path
* ``eager_reference``  DDIM-10 × 8 on ``predict_eager_reference`` (same network, same cycle)
* ``eager_reference_truncated``  the same for the truncated mode
* ``network_ddim10``   the network alone, DDIM-10 × 8 fast path, on each scene's features (no
  featurize, no scoring, no tracking)
* ``network_truncated2``  the same for the truncated mode
* ``scorer``           ``ScoringContext.from_scene`` + ``score`` of 8 recorded candidates alone
* ``fts_cycle``        the FTS proposer in the same cycle
* ``featurize``        ``featurize`` alone

The network is ``--checkpoint FILE`` when given, else the shipped checkpoint when there is one
(``$COMDRIVE_CHECKPOINT`` or the default path), else a randomly initialised default-config
model (latency does not depend on the weights; the report says which). ``--threads``: torch
intra-op threads (default 1, as the planner service). Wall-clock p50/p99 and CPU-time p50 per
variant; on a shared machine the wall clock also counts time waiting for a core (load averages
are reported).

The JSON (``--out``): flat ``<variant>_p50_ms`` / ``_p99_ms`` keys and the fast path's speed-ups,
plus ``planner_bench`` with the set-up and ``wall_ms`` / ``cpu_p50_ms`` of every variant. (The
network-alone figures were a separate benchmark, ``python -m services.planner.diffusion.bench``;
they are the ``network_*`` variants here.)
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable

import numpy as np

log = logging.getLogger(__name__)

SCENARIO = "highway-4-2.0"
SEED = 1000
ROLLOUT_STEPS = 80
WARMUP = 5


def recorded_scenes(scenario: str = SCENARIO, seed: int = SEED, steps: int = ROLLOUT_STEPS):
    """SceneStates of the first ``steps`` steps of an expert rollout."""
    from services.sim.adapter import HighwaySim

    sim = HighwaySim(scenario, seed, expert=True, render=False)
    scenes = [sim.reset()]
    while not sim.done and len(scenes) < steps:
        scenes.append(sim.step(None))
    sim.close()
    return scenes


def _bench_model(checkpoint=None):
    """(model, description): ``checkpoint`` (a path or a loaded ``DiffusionPlanner``), else the
    shipped checkpoint, else a random default-config model."""
    import torch

    from services.planner.diffusion.policy import DiffusionPlanner
    from services.planner.diffusion_proposer import default_checkpoint_path, load_planner

    if isinstance(checkpoint, DiffusionPlanner):
        return checkpoint.eval(), "the given model"
    if checkpoint is not None:
        return load_planner(checkpoint), f"checkpoint {checkpoint}"
    path = default_checkpoint_path()
    if path.is_file():
        return load_planner(path), f"checkpoint {path}"
    torch.manual_seed(0)
    model = DiffusionPlanner().eval()
    rng = np.random.default_rng(0)  # anchors for the truncated mode: straight plans, 15-30 m/s
    speeds = rng.uniform(15, 30, size=(256, 1, 1))
    plans = np.concatenate([speeds * 0.5 * np.arange(1, 7)[None, :, None],
                            rng.normal(0, 1, size=(256, 6, 1))], axis=-1)
    model.fit_anchors(plans)
    return model, f"random init, default config (no checkpoint at {path}; latency does not depend on the weights)"


def _stats_ms(seconds: list[float]) -> tuple[float, float]:
    a = np.asarray(seconds) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def _time_interleaved(cases: dict[str, Callable[[int], object]], cycles: list, n_scenes: int,
                      n_iters: int) -> tuple[dict[str, list[float]], dict[str, list[float]]]:
    """Wall and CPU seconds of ``n_iters`` calls of each case, by name: call ``it`` of every case
    runs scene ``it % n_scenes``, the cases in an order rotated by one each time (no variant
    always runs first), and the ``cycles`` restart with the scenes (an episode's history)."""
    names = list(cases)
    wall: dict[str, list[float]] = {k: [] for k in names}
    cpu: dict[str, list[float]] = {k: [] for k in names}
    for it in range(n_iters):
        i = it % n_scenes
        if i == 0:
            for cycle in cycles:
                cycle.reset()
        shift = it % len(names)
        for name in names[shift:] + names[:shift]:
            c0, w0 = time.process_time(), time.perf_counter()
            cases[name](i)
            wall[name].append(time.perf_counter() - w0)
            cpu[name].append(time.process_time() - c0)
    return wall, cpu


def _figures(wall: dict[str, list[float]], cpu: dict[str, list[float]], info: dict) -> dict:
    """The bench's figures: p50 and p99 wall milliseconds of each variant as flat keys (what the
    results files keep), the speed-ups, and under ``planner_bench`` ``info`` with every
    variant's wall and CPU figures."""
    names = list(wall)
    stats = {name: _stats_ms(wall[name]) for name in names}
    cpu_p50 = {name: _stats_ms(cpu[name])[0] for name in names}
    out = {
        "ddim10_p50_ms": stats["ddim10"][0],
        "ddim10_p99_ms": stats["ddim10"][1],
        "truncated2_p50_ms": stats["truncated2"][0],
        "truncated2_p99_ms": stats["truncated2"][1],
        "eager_reference_p50_ms": stats["eager_reference"][0],
        "eager_reference_p99_ms": stats["eager_reference"][1],
        "eager_reference_truncated_p50_ms": stats["eager_reference_truncated"][0],
        "speedup_vs_eager": stats["eager_reference"][0] / stats["ddim10"][0],
        "speedup_vs_eager_truncated": stats["eager_reference_truncated"][0] / stats["truncated2"][0],
        "network_ddim10_p50_ms": stats["network_ddim10"][0],
        "network_ddim10_p99_ms": stats["network_ddim10"][1],
        "network_truncated2_p50_ms": stats["network_truncated2"][0],
        "network_truncated2_p99_ms": stats["network_truncated2"][1],
        "scorer_p50_ms": stats["scorer"][0],
        "scorer_p99_ms": stats["scorer"][1],
        "fts_cycle_p50_ms": stats["fts_cycle"][0],
        "fts_cycle_p99_ms": stats["fts_cycle"][1],
        "featurize_p50_ms": stats["featurize"][0],
        "planner_bench": {
            **info,
            "wall_ms": {name: {"p50": stats[name][0], "p99": stats[name][1]} for name in names},
            "cpu_p50_ms": cpu_p50,
        },
    }
    return out


def _cases(model, scenes: list) -> tuple[dict[str, Callable[[int], object]], dict[str, object]]:
    """The timed variants, by name, each a call on scene ``i``: the planning cycles (fast and
    eager diffusion, FTS), the network alone, the scorer alone and ``featurize``; and the cycles,
    which keep an episode's history."""
    import torch

    from services.planner.context import ScoringContext
    from services.planner.core import FixedTrajectorySet, PlanningCycle
    from services.planner.diffusion.features import featurize
    from services.planner.diffusion_proposer import DiffusionProposer, SamplingOptions
    from services.planner.scorer import score

    cfg = model.config
    n_a = cfg.n_anchors

    def diffusion(mode: str, reference: bool = False) -> PlanningCycle:
        proposer = DiffusionProposer(model, SamplingOptions(n_anchors=n_a, mode=mode), threads=None,
                                     reference=reference)
        return PlanningCycle(proposer)

    cycles: dict[str, PlanningCycle] = {
        "ddim10": diffusion("ddim"),
        "truncated2": diffusion("truncated"),
        "eager_reference": diffusion("ddim", reference=True),
        "eager_reference_truncated": diffusion("truncated", reference=True),
        "fts_cycle": PlanningCycle(FixedTrajectorySet()),
    }
    # the scorer alone, on the candidates the fast DDIM cycle made for each scene, and the
    # network alone, on the features that cycle made (its history slots filled as it drove)
    recorder = diffusion("ddim")
    spec = cfg.feature_spec()
    features, candidates = [], []
    for s in scenes:
        features.append(featurize(s, recorder.proposer.history_for(s), spec))
        candidates.append(recorder.run(s).candidates)
    history = cycles["ddim10"].proposer.history_for  # featurize with realistic history slots
    networks = {"network_ddim10": "ddim", "network_truncated2": "truncated"}
    noise = torch.Generator().manual_seed(0)

    def make_case(name: str) -> Callable[[int], object]:
        if name in cycles:
            return lambda i: cycles[name].run(scenes[i])
        if name in networks:
            return lambda i: model.predict(features[i], n_anchors=n_a, mode=networks[name], generator=noise)
        if name == "scorer":
            return lambda i: score(candidates[i], ScoringContext.from_scene(scenes[i]))
        return lambda i: featurize(scenes[i], history(scenes[i]), spec)

    names = [*cycles, *networks, "scorer", "featurize"]
    cases = {name: make_case(name) for name in names}
    return cases, cycles


def run_planner_bench(n_iters: int = 300, threads: int = 1, verbose: bool = False,
                      checkpoint=None, scenes: list | None = None) -> dict:
    """Time every variant ``n_iters`` times, interleaved; returns the figures (flat keys).

    ``checkpoint``: a path or a loaded ``DiffusionPlanner`` (default: see :func:`_bench_model`);
    ``scenes``: the SceneStates to replay (default: :func:`recorded_scenes`)."""
    import torch

    if n_iters < 1:
        raise ValueError(f"n_iters must be >= 1, got {n_iters}")
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        described = f"{len(scenes)} given scenes" if scenes is not None else None
        scenes = list(scenes) if scenes is not None else recorded_scenes()
        described = described or f"{SCENARIO} seed {SEED}, {len(scenes)} expert steps"
        model, source = _bench_model(checkpoint)
        cfg = model.config

        cases, cycles = _cases(model, scenes)
        for name, fn in cases.items():
            for i in range(WARMUP):
                fn(i % len(scenes))
        for cycle in cycles.values():
            cycle.reset()

        load_before = os.getloadavg()
        t0 = time.perf_counter()
        wall, cpu = _time_interleaved(cases, list(cycles.values()), len(scenes), n_iters)
        seconds = time.perf_counter() - t0
        load_after = os.getloadavg()
    finally:
        torch.set_num_threads(prev_threads)

    out = _figures(wall, cpu, {
        "model": source, "ddim_steps": cfg.ddim_steps, "truncated_steps": cfg.truncated_steps,
        "n_anchors": cfg.n_anchors, "params": int(sum(p.numel() for p in model.parameters())), "iters": n_iters,
        "threads": threads, "scenes": described, "seconds": seconds,
        "loadavg_before": load_before[0], "loadavg_after": load_after[0],
    })
    if verbose:
        print_report(out)
    return out


def print_report(result: dict) -> None:
    """The figures as a table (one row per variant)."""
    from services.common.table import table

    meta = result["planner_bench"]
    print(f"planner cycle bench (featurize + network + DATS + tracker): {meta['iters']} iters, "
          f"{meta['threads']} thread(s), {meta['params'] / 1e6:.2f} M params, "
          f"load avg {meta['loadavg_before']:.2f} -> {meta['loadavg_after']:.2f}")
    print(f"  network: {meta['model']}")
    print(f"  scenes:  {meta['scenes']}")
    labels = {
        "ddim10": f"DDIM-{meta['ddim_steps']} x{meta['n_anchors']} cycle, fast",
        "truncated2": f"truncated-{meta['truncated_steps']} x{meta['n_anchors']} cycle, fast",
        "eager_reference": f"DDIM-{meta['ddim_steps']} x{meta['n_anchors']} cycle, eager reference",
        "eager_reference_truncated": f"truncated-{meta['truncated_steps']} x{meta['n_anchors']} cycle, eager ref.",
        "network_ddim10": f"DDIM-{meta['ddim_steps']} x{meta['n_anchors']} network alone, fast",
        "network_truncated2": f"truncated-{meta['truncated_steps']} x{meta['n_anchors']} network alone, fast",
        "fts_cycle": "FTS cycle",
        "scorer": "DATS scorer alone (8 candidates)",
        "featurize": "featurize alone",
    }
    rows = [{"case": labels.get(name, name), "p50": w["p50"], "p99": w["p99"], "cpu": meta["cpu_p50_ms"][name]}
            for name, w in meta["wall_ms"].items()]
    print(table(rows, [("case", "case", "s"), ("p50", "p50 ms", ".2f"), ("p99", "p99 ms", ".2f"),
                       ("cpu", "cpu p50 ms", ".2f")]))
    print(f"  speed-up of the fast path over the eager reference (p50): DDIM "
          f"{result['speedup_vs_eager']:.1f}x, truncated {result['speedup_vs_eager_truncated']:.1f}x")
