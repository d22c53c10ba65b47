"""Expert data collection for the diffusion planner (`comdrive collect`).

Rollouts of highway-env's IDM/MOBIL ego over the benchmark scenarios on seeds < 1000, with
per-seed behaviour variation (desired speed, politeness, time gap) so the data is
multi-modal. Each recorded step k (with a full 3 s future) yields one sample:

* the planner's conditions at k (``featurize``): scene, kinematics, the expert's set speed
  (its IDM target speed, ``set_speed``), and as history the
  expert's own earlier futures — the 3 s futures it went on to drive from steps
  k − HISTORY_OFFSETS_STEPS — exactly as the closed-loop planner later feeds its own
  earlier selected plans;
* ``target`` (6, 2): the expert's future positions at +0.5 … +3 s, ego frame of k;
* ``agents_future`` (12, 6, 2) and ``agents_future_mask`` (12, 6): the true future centres
  of the same 12 agents, in the same slots as ``features["agents"]``, ego frame of k
  (for the open-loop collision rate);
* ``seed``, ``step``, ``scenario`` (index into SCENARIO_NAMES).

:func:`expert_samples` yields these per step (with the SceneState, which the open-loop
evaluation needs for the scorer's context); :func:`collect_episode` stacks them.

On disk: ``DIR/{train,val,test}.npz`` (one dict of arrays per split) and ``DIR/meta.json``
(scenarios, seed ranges, sample counts, the arrays' sha256). Splits are by seed: train
0–799, val 800–899, test 900–999; evaluation uses seeds ≥ 1000. Deterministic per seed.
A split asked with 0 episodes is not collected; its earlier file and meta entry stay.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from services.common.executors import open_executor
from services.common.geometry import world_to_ego, wrap_angle
from services.common.contract.scene import SceneState
from services.common.workers import exit_with_parent
# History = the expert's futures from HISTORY_OFFSETS_STEPS steps ago (0.5 s and 1.0 s).
from services.planner.diffusion.features import (
    HISTORY_OFFSETS_STEPS,
    FeatureSpec,
    HistoryPlan,
    featurize,
    stack_features,
)
from services.sim.adapter import ExpertParams, HighwaySim
from services.sim.scenarios import BENCHMARK_SCENARIOS, SCENARIOS, Scenario, get_scenario

log = logging.getLogger(__name__)

SCENARIO_NAMES: tuple[str, ...] = BENCHMARK_SCENARIOS
SPLITS: dict[str, range] = {"train": range(0, 800), "val": range(800, 900), "test": range(900, 1000)}
HORIZON = 6
WAYPOINT_STEPS = 5  # 0.5 s at 10 Hz
N_AGENTS = 12
AGENT_RADIUS_M = 80.0


def expert_params_for(scenario: str, seed: int) -> ExpertParams:
    """Per-seed behaviour variation of the expert (deterministic)."""
    rng = np.random.default_rng(10_000 + seed * 7 + SCENARIO_NAMES.index(scenario))
    v_min, v_max = SCENARIOS[scenario].speed_band_mps
    return ExpertParams(
        target_speed_mps=float(rng.uniform(v_min + 0.3 * (v_max - v_min), v_max + 1.0)),
        politeness=float(rng.uniform(0.0, 0.5)),
        time_wanted_s=float(rng.uniform(1.0, 2.0)),
    )


def set_speed_of(scene: SceneState, params: ExpertParams) -> float:
    """The expert's set speed (its IDM target speed; None means the top of the speed band)."""
    return float(params.target_speed_mps) if params.target_speed_mps else float(scene.speed_max_mps)


def _future(poses: np.ndarray, k: int) -> np.ndarray:
    """Expert positions at k+5 … k+30 in the ego frame of k: (6, 2)."""
    idx = k + WAYPOINT_STEPS * np.arange(1, HORIZON + 1)
    return world_to_ego(poses[idx, :2], poses[k, :2], poses[k, 2])


@dataclasses.dataclass
class ExpertSample:
    """One recorded step k of an expert episode (everything in the ego frame of k).

    ``features`` is what the planner is conditioned on (``featurize`` with the expert's own
    earlier futures as history); the rest are labels: ``target`` (6, 2), ``agents_future``
    (12, 6, 2) / ``agents_future_mask`` (12, 6) (the same slots as ``features["agents"]``) and
    ``agents_future_heading_rad`` (12, 6), relative to the ego heading at k (for the open-loop
    collision boxes; not stored in the dataset). ``scene`` is the full SceneState of k.
    """

    scenario: str
    seed: int
    step: int
    scene: SceneState
    features: dict[str, np.ndarray]
    target: np.ndarray
    agents_future: np.ndarray
    agents_future_mask: np.ndarray
    agents_future_heading_rad: np.ndarray


def _scenario_with_duration(scenario: str, duration_s: float | None) -> Scenario | str:
    return scenario if duration_s is None else get_scenario(scenario, duration=float(duration_s))


def expert_samples(
    scenario: str, seed: int, duration_s: float | None = None, spec: FeatureSpec | None = None
) -> Iterator[ExpertSample]:
    """Roll out one expert episode and yield every step that has a full 3 s future, in order.

    Deterministic per (scenario, seed): the open-loop evaluation re-runs the test seeds with it
    to get back the scenes the dataset was made from. ``duration_s`` overrides the scenario's
    episode length (short episodes for tests); ``spec``: how the features are made (default
    ``FeatureSpec()``, what ``comdrive collect`` writes; the open loop passes its checkpoint's).
    """
    spec = spec or FeatureSpec()
    params = expert_params_for(scenario, seed)
    sim = HighwaySim(
        _scenario_with_duration(scenario, duration_s), seed, expert=True,
        expert_params=params, render=False,
    )
    scenes = [sim.reset()]
    agent_tracks: list[dict[int, tuple[float, float, float]]] = [sim.agent_positions()]
    while not sim.done:
        scenes.append(sim.step(None))
        agent_tracks.append(sim.agent_positions())
    sim.close()
    crashed_at = next((i for i, s in enumerate(scenes) if s.crashed), None)
    last = (crashed_at if crashed_at is not None else len(scenes)) - 1
    poses = np.array([[s.ego.x_m, s.ego.y_m, s.ego.heading_rad] for s in scenes])
    span = WAYPOINT_STEPS * HORIZON
    for k in range(0, last - span + 1):
        scene = scenes[k]
        history = []
        for off in HISTORY_OFFSETS_STEPS:
            j = k - off
            history.append(
                HistoryPlan(_future(poses, j), tuple(poses[j]), scenes[j].sim_time_s) if j >= 0 else None
            )
        features = featurize(scene, history, spec, set_speed_mps=set_speed_of(scene, params))
        # the same agent slots as featurize: nearest first within the radius, ties by id
        ego_xy = poses[k, :2]
        pos = np.array([(a.x_m, a.y_m) for a in scene.agents]) if scene.agents else np.zeros((0, 2))
        dist = np.linalg.norm(pos - ego_xy, axis=1) if len(pos) else np.zeros(0)
        ids = np.array([a.id for a in scene.agents])
        order = [i for i in np.lexsort((ids, dist)) if dist[i] <= AGENT_RADIUS_M][:N_AGENTS]
        af = np.zeros((N_AGENTS, HORIZON, 2), dtype=np.float32)
        am = np.zeros((N_AGENTS, HORIZON), dtype=np.float32)
        ah = np.zeros((N_AGENTS, HORIZON), dtype=np.float64)
        for slot, i in enumerate(order):
            agent_id = scene.agents[i].id
            for h in range(HORIZON):
                track = agent_tracks[k + WAYPOINT_STEPS * (h + 1)]
                if agent_id in track:
                    x, y, heading = track[agent_id]
                    af[slot, h] = world_to_ego(np.array([x, y]), poses[k, :2], poses[k, 2])
                    am[slot, h] = 1.0
                    ah[slot, h] = wrap_angle(heading - poses[k, 2])
        yield ExpertSample(
            scenario=scenario, seed=seed, step=k, scene=scene, features=features,
            target=_future(poses, k), agents_future=af, agents_future_mask=am,
            agents_future_heading_rad=ah,
        )


def collect_episode(
    scenario: str, seed: int, duration_s: float | None = None
) -> dict[str, np.ndarray] | None:
    """One expert episode → stacked samples (or None when it is too short)."""
    samples = list(expert_samples(scenario, seed, duration_s))
    if not samples:
        return None
    out = stack_features([s.features for s in samples])
    out["target"] = np.stack([s.target for s in samples]).astype(np.float32)
    out["agents_future"] = np.stack([s.agents_future for s in samples])
    out["agents_future_mask"] = np.stack([s.agents_future_mask for s in samples])
    out["seed"] = np.full(len(samples), seed, dtype=np.int64)
    out["step"] = np.array([s.step for s in samples], dtype=np.int64)
    out["scenario"] = np.full(len(samples), SCENARIO_NAMES.index(scenario), dtype=np.int64)
    return out


def _job(args: tuple[str, int]) -> tuple[str, int, dict[str, np.ndarray] | None]:
    os.environ.setdefault("XDG_RUNTIME_DIR", f"/tmp/comdrive-xdg-{os.getuid()}")
    scenario, seed = args
    return scenario, seed, collect_episode(scenario, seed)


def _process_pool(workers: int) -> ProcessPoolExecutor:
    """``workers`` processes for the episodes, each gone with its parent."""
    return ProcessPoolExecutor(max_workers=workers, initializer=exit_with_parent, initargs=(os.getpid(),))


def _concat(chunks: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}


def array_hash(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(arrays):
        h.update(key.encode())
        h.update(np.ascontiguousarray(arrays[key]).tobytes())
    return h.hexdigest()


def _kept_splits(out_dir: Path, meta: dict, skipped: set[str]) -> dict:
    """The entries of ``out_dir/meta.json`` for splits not collected now (asked with 0 episodes)
    whose file is still there, when that meta has the same scenarios and history offsets; an
    entry from another recipe is dropped (its split would not match the new ones)."""
    path = out_dir / "meta.json"
    if not skipped or not path.is_file():
        return {}
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(old, dict) or not isinstance(old.get("splits"), dict):
        return {}
    if (old.get("scenarios") != meta["scenarios"] or old.get("history_offsets_steps") != meta["history_offsets_steps"]
            or old.get("lane_route", False) != meta["lane_route"]):
        log.warning("%s is from another recipe: its other splits are no longer listed", path)
        return {}
    return {s: e for s, e in old["splits"].items() if s in skipped and (out_dir / f"{s}.npz").is_file()}


def collect(
    out_dir: Path,
    scenarios: Iterable[str],
    episodes_per_split: dict[str, int],
    workers: int = 1,
    progress: Callable[[str, int, int], None] | None = None,
    executor: str = "local",
    ray_address: str | None = None,
) -> dict:
    """Collect every split; returns the meta dict (also written to ``out_dir/meta.json``).
    The episodes run in this process, in ``workers`` processes, or as Ray tasks (``executor``,
    ``services.common.executors``); the arrays are the same."""
    scenarios = list(scenarios)
    for name in scenarios:
        if name not in SCENARIOS:
            raise ValueError(f"unknown scenario {name!r}; valid: {', '.join(SCENARIO_NAMES)}")
    for split, n_eps in episodes_per_split.items():
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; valid: {', '.join(SPLITS)}")
        if n_eps < 0:
            raise ValueError(f"{split}: episodes must be >= 0, got {n_eps}")
    if not any(episodes_per_split.values()):
        raise ValueError("nothing to collect: every split has 0 episodes")
    out_dir.mkdir(parents=True, exist_ok=True)
    meta: dict = {"scenarios": scenarios, "history_offsets_steps": list(HISTORY_OFFSETS_STEPS),
                  "lane_route": FeatureSpec().lane_route, "splits": {}}
    meta["splits"] = _kept_splits(out_dir, meta, {s for s, n in episodes_per_split.items() if n == 0})
    pool = open_executor(executor, workers, ray_address, _process_pool, exit_with_parent)
    try:
        for split, n_eps in episodes_per_split.items():
            if n_eps == 0:
                continue  # not asked for: an earlier collection of it (same recipe) stays listed
            seeds = list(SPLITS[split])[:n_eps]
            jobs = [(sc, seed) for seed in seeds for sc in scenarios]
            chunks: list[dict[str, np.ndarray]] = []
            # in job order whatever order the workers finished in: the same arrays as the serial run
            for _, _, data in (map(_job, jobs) if pool is None else pool.map(_job, jobs, chunksize=2)):
                if data is not None:
                    chunks.append(data)
                if progress:
                    progress(split, len(chunks), len(jobs))
            if not chunks:
                raise RuntimeError(f"split {split}: no samples collected")
            arrays = _concat(chunks)
            tmp = out_dir / f".{split}.tmp.npz"
            np.savez_compressed(tmp, **arrays)
            tmp.replace(out_dir / f"{split}.npz")  # never leave a half-written split behind
            meta["splits"][split] = {
                "seeds": [seeds[0], seeds[-1]],
                "episodes": len(jobs),
                "samples": int(arrays["target"].shape[0]),
                "sha256": array_hash(arrays),
            }
            log.info("%s: %d samples", split, arrays["target"].shape[0])
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    (out_dir / "meta.json").write_text(json.dumps(meta, indent=2))
    return meta
