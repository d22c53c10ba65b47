"""In-process closed-loop runner (no bus): sim → planner cycle → tracker → sim.

The same :class:`~services.planner.core.PlanningCycle` runs here and inside the planner
service, so a lockstep stack run must reproduce these trajectories exactly.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed

import numpy as np

from services.common.executors import open_executor
from services.common.contract.scene import SceneState
from services.common.workers import exit_with_parent
from services.eval import contexts, metrics
from services.eval.report import intervals as report_intervals
from services.planner.core import PlanningCycle, make_proposer
from services.sim.adapter import ExpertParams, HighwaySim
from services.sim.scenarios import Scenario, get_scenario
from services.style.facts import facts_from_scene

log = logging.getLogger(__name__)

PLANNERS = ("expert", "fts", "diffusion", "diffusion-avg")
#: The per-episode figures of :func:`driving_style_figures`, averaged over episodes in the report.
STYLE_FIGURES = ("time_headway_s_mean", "time_headway_s_p10", "headway_under_1s_share", "lane_changes_per_km",
                 "rms_accel_mps2", "rms_jerk_mps3")

#: What the planning cycle took, as (report key prefix, :class:`EpisodeRecord` counter): each is
#: reported as ``<prefix>_rate``, the share of the episode's cycles.
CYCLE_KINDS = (("fallback", "fallbacks"), ("escape", "escapes"), ("start", "starts"), ("back_off", "back_offs"),
               ("slower", "slowers"))

#: Called every step before planning; returns (weights, style) in force, or None to keep them.
StyleHook = Callable[[SceneState, HighwaySim], "tuple[dict[str, float], str | None] | None"]


@dataclasses.dataclass
class EpisodeRecord:
    """Everything measured in one episode."""

    scenario: str
    seed: int
    planner: str
    dt_s: float
    xs: list[float] = dataclasses.field(default_factory=list)
    ys: list[float] = dataclasses.field(default_factory=list)
    headings: list[float] = dataclasses.field(default_factory=list)
    speeds: list[float] = dataclasses.field(default_factory=list)
    plans: list[np.ndarray] = dataclasses.field(default_factory=list)  # (6, 2) ego frame
    latencies_ms: list[float] = dataclasses.field(default_factory=list)
    fallbacks: int = 0  # cycles whose selected plan was a fallback (braking member)
    escapes: int = 0  # cycles whose selected plan was an escape (MOBIL-gated lane change)
    starts: int = 0  # cycles whose selected plan was the start member (``fts.start_members``)
    back_offs: int = 0  # cycles that backed off from a car reversing into the ego (``planner.backoff``)
    slowers: int = 0  # cycles whose selected plan was an own one's path driven slower (``core.with_slower_paths``)
    crashed: bool = False
    offroad: bool = False
    steps: int = 0
    styles: list[str | None] = dataclasses.field(default_factory=list)
    #: Time headway to the leader in the ego's lane (s) per step, nan without one within 100 m.
    headways_s: list[float] = dataclasses.field(default_factory=list)
    lane_indices: list[int] = dataclasses.field(default_factory=list)
    #: The part of the road the ego drove in per step (``HighwaySim.context``), "" without parts.
    contexts: list[str] = dataclasses.field(default_factory=list)

    def add_scene(self, scene: SceneState) -> None:
        """Record the ego's state of one step."""
        self.headways_s.append(time_headway_s(scene))
        self.lane_indices.append(scene.lane_index)
        self.xs.append(scene.ego.x_m)
        self.ys.append(scene.ego.y_m)
        self.headings.append(scene.ego.heading_rad)
        self.speeds.append(scene.ego.speed_mps)
        self.crashed |= scene.crashed
        self.offroad |= not scene.on_road

    def kinematics(self) -> metrics.Kinematics:
        return metrics.kinematics_from_states(np.array(self.speeds), np.array(self.headings), self.dt_s)

    def progress_m(self) -> float:
        return float(_step_lengths(self).sum())


def time_headway_s(scene: SceneState) -> float:
    """Bumper gap to the leader in the ego's lane over the ego's speed (s; speed floored at
    1 m/s), nan without a leader within ``facts.GAP_HORIZON_M``."""
    gap = facts_from_scene(scene).nearest_ahead_gap_m
    return math.nan if gap is None else gap / max(scene.ego.speed_mps, 1.0)


def driving_style_figures(record: EpisodeRecord) -> dict:
    """How the car drove: time headway to the leader (mean and 10th percentile over the steps
    with one), the share of all steps under 1 s of headway, lane changes per km, and the RMS of the
    executed longitudinal acceleration and jerk."""
    thw = np.array(record.headways_s, dtype=float)
    known = thw[np.isfinite(thw)]
    lanes = np.array(record.lane_indices)
    changes = int((np.diff(lanes) != 0).sum()) if len(lanes) > 1 else 0
    km = record.progress_m() / 1000.0
    k = record.kinematics()
    return {
        "time_headway_s_mean": float(known.mean()) if known.size else math.nan,
        "time_headway_s_p10": float(np.percentile(known, 10)) if known.size else math.nan,
        "headway_under_1s_share": float((known < 1.0).sum() / len(thw)) if len(thw) else math.nan,
        "lane_changes": changes,
        "lane_changes_per_km": changes / km if km > 0 else math.nan,
        "rms_accel_mps2": float(np.sqrt(np.mean(k.a_t**2))) if len(k.a_t) else math.nan,
        "rms_jerk_mps3": float(np.sqrt(np.mean(k.j_t**2))) if len(k.j_t) else math.nan,
    }


def style_effect(record: EpisodeRecord) -> dict[str, dict]:
    """Per style in force ("base" where none): the share of the episode's steps it was in force, and
    the mean speed and time headway to the leader over those steps."""
    n = min(len(record.styles), len(record.speeds))
    out: dict[str, dict] = {}
    if not n:
        return out
    styles = np.array([s or "base" for s in record.styles[:n]])
    speeds = np.array(record.speeds[:n], dtype=float)
    thw = np.array(record.headways_s[:n], dtype=float)
    for style in dict.fromkeys(styles):
        mask = styles == style
        known = thw[mask & np.isfinite(thw)]
        out[str(style)] = {"share": float(mask.mean()), "mean_speed_mps": float(speeds[mask].mean()),
                           "time_headway_s_mean": float(known.mean()) if known.size else math.nan}
    return out


def merge_style_effects(episodes: list[dict]) -> dict[str, dict]:
    """:func:`style_effect` over several episodes (each summary's ``style_effect`` and ``steps``),
    weighted by steps."""
    acc: dict[str, list[float]] = {}
    total = 0
    for e in episodes:
        total += e.get("steps", 0)
        for style, fig in e.get("style_effect", {}).items():
            steps = fig["share"] * e.get("steps", 0)
            a = acc.setdefault(style, [0.0, 0.0, 0.0, 0.0])
            a[0] += steps
            a[1] += steps * fig["mean_speed_mps"]
            if math.isfinite(fig["time_headway_s_mean"]):
                a[2] += steps * fig["time_headway_s_mean"]
                a[3] += steps
    return {style: {"share": a[0] / total if total else math.nan,
                    "mean_speed_mps": a[1] / a[0] if a[0] else math.nan,
                    "time_headway_s_mean": a[2] / a[3] if a[3] else math.nan} for style, a in acc.items()}


def run_episode(
    scenario: Scenario | str,
    seed: int,
    planner: str,
    cycle: PlanningCycle | None = None,
    style_hook: StyleHook | None = None,
    expert_params: ExpertParams | None = None,
    on_step: Callable[[SceneState], None] | None = None,
    reference_sim: bool | None = None,
    on_sim: Callable[[HighwaySim], None] | None = None,
) -> EpisodeRecord:
    """Run one episode with ``planner`` ("expert" lets highway-env's IDM/MOBIL drive).

    ``reference_sim``: step the traffic with highway-env's own code (default:
    ``$COMDRIVE_REFERENCE_SIM``); ``on_sim`` is called with the sim before its first reset
    (the sim benchmark times it)."""
    scenario = get_scenario(scenario) if isinstance(scenario, str) else scenario
    expert = planner == "expert"
    sim = HighwaySim(scenario, seed, expert=expert, expert_params=expert_params, render=style_hook is not None,
                     reference_sim=reference_sim)
    if on_sim is not None:
        on_sim(sim)
    if not expert and cycle is None:
        cycle = PlanningCycle(
            make_proposer(planner), average_candidates=planner == "diffusion-avg"
        )
    record = EpisodeRecord(scenario=scenario.name, seed=seed, planner=planner, dt_s=sim.dt_s)
    scene = sim.reset()
    if cycle is not None:
        cycle.reset()
    weights, style = None, None
    try:
        while True:
            record.add_scene(scene)
            record.contexts.append(sim.context())
            if on_step is not None:
                on_step(scene)
            if sim.done:
                break
            if style_hook is not None:
                update = style_hook(scene, sim)
                if update is not None:
                    weights, style = update
            record.styles.append(style)
            if cycle is None:
                scene = sim.step(None)
            else:
                result = cycle.run(scene, weights, style)
                record.plans.append(result.plan)
                record.latencies_ms.append(result.latency_ms)
                record.fallbacks += result.fallback
                record.escapes += result.escape
                record.starts += result.start
                record.back_offs += result.back_off
                record.slowers += result.slower
                scene = sim.step(result.control)
            record.steps += 1
    finally:
        sim.close()
    return record


def summarise_episode(record: EpisodeRecord, reference: EpisodeRecord | None) -> dict:
    """Per-episode figures (same keys as the aggregate, plus the seed)."""
    k = record.kinematics()
    comfort_exec = float(metrics.within_comfort_bounds(k).mean()) if len(record.speeds) else float("nan")
    if record.plans:
        comfort_plans = float(np.mean([metrics.plan_is_comfortable(p) for p in record.plans]))
        poses = list(zip(record.xs, record.ys, record.headings))
        consistency = [
            metrics.plan_shift_distance(record.plans[i - 1], record.plans[i], poses[i - 1], poses[i], record.dt_s)
            for i in range(1, len(record.plans))
        ]
        consistency = [c for c in consistency if math.isfinite(c)]
        tc = float(np.mean(consistency)) if consistency else float("nan")
    else:
        comfort_plans, tc = float("nan"), float("nan")
    comfort = (
        metrics.executed_comfort_metric(k, reference.kinematics()) if reference is not None else float("nan")
    )
    lat = metrics.percentiles(record.latencies_ms)
    return {
        "seed": record.seed,
        "steps": record.steps,
        "success": not record.crashed and not record.offroad,  # on the road throughout, too
        "collision": record.crashed,
        "offroad": record.offroad,
        "mean_speed_mps": float(np.mean(record.speeds)),
        "progress_m": record.progress_m(),
        "comfort_rate_executed": comfort_exec,
        "comfort_outside": metrics.comfort_outside(k),
        "comfort_rate_plans": comfort_plans,
        "comfort_metric": comfort,
        "temporal_consistency_m": tc,
        **{f"{kind}_rate": getattr(record, count) / len(record.plans) if record.plans else float("nan")
           for kind, count in CYCLE_KINDS},
        "planner_latency_ms": lat,
        **driving_style_figures(record),
        **({"style_effect": style_effect(record),
            "switching": contexts.switch_figures(record.styles, k.j_t, record.dt_s)} if any(record.styles) else {}),
        **({"per_context": contexts.context_figures(record.contexts, record.speeds, record.headways_s, k.a_t, k.j_t,
                                                    _step_lengths(record))} if any(record.contexts) else {}),
        **({"context_lags_s": contexts.context_lags(record.contexts, record.styles, record.dt_s)}
           if any(record.contexts) and any(record.styles) else {}),
    }


def _step_lengths(record: EpisodeRecord) -> np.ndarray:
    """The distance the ego drove in each step (m); the first step's is 0."""
    xy = np.stack([record.xs, record.ys], axis=1)
    return np.concatenate([[0.0], np.linalg.norm(np.diff(xy, axis=0), axis=1)]) if len(xy) else np.zeros(0)


def _nanmean(values: list[float]) -> float:
    arr = np.array([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    return float(arr.mean()) if arr.size else float("nan")


def aggregate(scenario: str, planner: str, episodes: list[dict], latencies: list[float]) -> dict:
    """The eval JSON: aggregate figures over episodes, their 95 % ``intervals``
    (``services.eval.report.intervals``) and ``per_episode``."""
    n = len(episodes)
    return {
        "scenario": scenario,
        "planner": planner,
        "episodes": n,
        "success_rate": sum(e["success"] for e in episodes) / n if n else float("nan"),
        "collision_rate": sum(e["collision"] for e in episodes) / n if n else float("nan"),
        "offroad_rate": sum(e["offroad"] for e in episodes) / n if n else float("nan"),
        "mean_speed_mps": _nanmean([e["mean_speed_mps"] for e in episodes]),
        "progress_m": _nanmean([e["progress_m"] for e in episodes]),
        "comfort_rate_executed": _nanmean([e["comfort_rate_executed"] for e in episodes]),
        "comfort_outside": _sum_counts(e["comfort_outside"] for e in episodes if "comfort_outside" in e),
        "comfort_rate_plans": _nanmean([e["comfort_rate_plans"] for e in episodes]),
        "comfort_metric": _nanmean([e["comfort_metric"] for e in episodes]),
        "temporal_consistency_m": _nanmean([e["temporal_consistency_m"] for e in episodes]),
        **{f"{kind}_rate": _nanmean([e.get(f"{kind}_rate", math.nan) for e in episodes]) for kind, _ in CYCLE_KINDS},
        **{key: _nanmean([e.get(key, math.nan) for e in episodes]) for key in STYLE_FIGURES},
        "planner_latency_ms": metrics.percentiles(latencies),
        **({"switching": contexts.pool_switches(episodes)} if any("switching" in e for e in episodes) else {}),
        **({"per_context": contexts.pool_contexts(episodes)} if any("per_context" in e for e in episodes) else {}),
        "intervals": report_intervals(episodes),
        "per_episode": episodes,
    }


#: The expert's episode of each (scenario, seed) this process has evaluated (:func:`evaluate`).
_REFERENCES: dict[tuple[str, int], EpisodeRecord] = {}


def evaluate(
    scenario: str,
    planner: str,
    seeds: list[int],
    progress: Callable[[int, dict], None] | None = None,
    style_hook_factory: Callable[[], StyleHook] | None = None,
    cycle_factory: Callable[[], PlanningCycle] | None = None,
    pool: Executor | None = None,
) -> dict:
    """Run ``planner`` on every seed (and the expert on the same seeds as the comfort
    reference) and aggregate.

    ``pool`` (:func:`worker_pool`): the seeds run in its worker processes, each episode as it
    would serially (:func:`_seed_job`), and the report is assembled in seed order, so it equals
    the serial one but for the latencies. The factories must then pickle (module-level
    callables or ``functools.partial`` of them, e.g. :func:`cycle_builder`); ``progress`` is
    called as the episodes finish."""
    if planner not in PLANNERS:
        raise ValueError(f"unknown planner {planner!r}; valid: {', '.join(PLANNERS)}")
    # the expert's episodes first, each once per process (several planners and regimes share them),
    # and every planner's job carries its reference instead of playing it again in its worker
    missing = [seed for seed in seeds if (scenario, seed) not in _REFERENCES]
    for seed, record in zip(missing, map_jobs(pool, _reference_job, [(scenario, seed) for seed in missing])):
        _REFERENCES[(scenario, seed)] = record
    jobs = [(scenario, planner, seed, style_hook_factory, cycle_factory, _REFERENCES[(scenario, seed)])
            for seed in seeds]
    if pool is None:
        results = []
        for job in jobs:
            results.append(_seed_job(job))
            if progress is not None:
                progress(job[2], results[-1][0])
    else:
        futures = {pool.submit(_seed_job, job): i for i, job in enumerate(jobs)}
        results = [None] * len(jobs)
        for future in as_completed(futures):
            i = futures[future]
            results[i] = future.result()
            if progress is not None:
                progress(seeds[i], results[i][0])
    # in seed order whatever order the workers finished in: the same report as the serial run
    episodes = [summary for summary, _, _ in results]
    latencies = [ms for _, lat, _ in results for ms in lat]
    style_summaries = [s for _, _, s in results if s is not None]
    report = aggregate(scenario, planner, episodes, latencies)
    if style_summaries:
        report["style"] = {
            "decisions": sum(s["style_decisions"] for s in style_summaries),
            "accepted": sum(s["style_accepted"] for s in style_summaries),
            "rejections": _sum_counts(s["style_rejections"] for s in style_summaries),
            "styles": _sum_counts(s["style_styles"] for s in style_summaries),
        }
    return report


def map_jobs(pool: Executor | None, fn: Callable, jobs: list, progress: Callable[[], None] | None = None) -> list:
    """``fn`` over ``jobs``, in ``pool`` where there is one, results in the jobs' order;
    ``progress()`` after each result."""
    results = (fn(job) for job in jobs) if pool is None else (f.result() for f in [pool.submit(fn, job) for job in jobs])
    out = []
    for result in results:
        out.append(result)
        if progress is not None:
            progress()
    return out


def _reference_job(job: tuple[str, int]) -> EpisodeRecord:
    """The expert's episode of one (scenario, seed): the comfort reference of every planner."""
    scenario, seed = job
    return run_episode(scenario, seed, "expert")


def _seed_job(job: tuple) -> tuple[dict, list[float], dict | None]:
    """One seed of :func:`evaluate`: (episode summary, planner latencies in ms, style summary
    or None). ``job``: (scenario, planner, seed, style_hook_factory, cycle_factory, the expert's
    record of that seed)."""
    scenario, planner, seed, style_hook_factory, cycle_factory, reference = job
    style_summary = None
    if planner == "expert":
        record = reference
    else:
        hook = style_hook_factory() if style_hook_factory else None
        record = run_episode(
            scenario,
            seed,
            planner,
            cycle=cycle_factory() if cycle_factory else None,
            style_hook=hook,
        )
        if hook is not None and hasattr(hook, "summary"):
            style_summary = hook.summary()
    return summarise_episode(record, reference), list(record.latencies_ms), style_summary


@functools.cache
def _cached_cycle(planner: str, options: tuple[tuple[str, object], ...]) -> PlanningCycle:
    return PlanningCycle(make_proposer(planner, **dict(options)), average_candidates=planner == "diffusion-avg")


def cycle_builder(planner: str, **options) -> Callable[[], PlanningCycle]:
    """A picklable factory of ``planner``'s cycle with proposer ``options`` (hashable values):
    built once per process and reused (:func:`run_episode` resets it every episode), so a
    worker process loads the diffusion model once."""
    return functools.partial(_cached_cycle, planner, tuple(sorted(options.items())))


def _init_worker(parent: int | None = None) -> None:
    """A worker process of :func:`worker_pool`: one torch thread (several workers share the cores),
    gone with the parent, pid ``parent`` where given (``services.common.workers``)."""
    exit_with_parent(parent)
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def worker_pool(workers: int) -> ProcessPoolExecutor:
    """``workers`` processes for :func:`evaluate`'s ``pool``, each on one torch thread. They are
    spawned, never forked: a fork copies torch's thread pools and any zenoh session of the parent
    (docs/design/bus.md, "Pitfalls")."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_init_worker, initargs=(os.getpid(),))


def episode_executor(workers: int, executor: str = "local", ray_address: str | None = None) -> Executor | None:
    """:func:`evaluate`'s ``pool`` for ``--executor`` and ``--workers``: None (serial) for one local
    worker, :func:`worker_pool` for several, or Ray tasks whose worker processes are set up as
    :func:`worker_pool`'s (``services.common.executors``). Raises ``ExecutorError`` (one line)."""
    return open_executor(executor, workers, ray_address, worker_pool, _init_worker)


def _sum_counts(dicts) -> dict[str, int]:
    total: dict[str, int] = {}
    for d in dicts:
        for k, v in d.items():
            total[k] = total.get(k, 0) + v
    return total
