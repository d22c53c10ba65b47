"""Open-loop evaluation on held-out expert data (docs/design/evaluation.md, "Metrics").

    comdrive open-loop --planner diffusion --data data/expert --out results/ol.json

For every sampled step of the TEST split the planner proposes candidates, DATS picks one
(the candidates' mean for ``diffusion-avg``; the back-off where the planning cycle would back
off, ``planner.backoff``), and the selected plan is compared with what really happened:

* L2 at 1 s / 2 s / 3 s: distance (m) between the selected plan and the expert's future at
  waypoints 2, 4, 6 (0.5 s apart), and the average of the three;
* collision rate at 1 s / 2 s / 3 s (%): share of samples whose selected plan's BARE ego box
  (the scorer's ``ego_boxes(inflate=False)``: heading along each segment) overlaps an agent's
  TRUE future box at the same waypoint time, at any waypoint up to T (cumulative), counting only
  agents present at that time (``agents_future_mask``), and the average of the three;
* comfort metric: the paper's metric (``metrics.comfort_metric``) of the selected plan's
  waypoint kinematics against the expert target's, averaged over samples.

The dataset holds the planner's conditions and the labels but not the scorer's context (lanes,
agents' velocities, target), so the test samples are regenerated: the expert episodes of the
test seeds in ``DIR/meta.json`` are re-run (``collect.expert_samples``: deterministic per seed),
which gives back each step's SceneState next to its features and labels; ``stride`` keeps every
K-th step.

Warm-up: a sample from the first ``warmup_steps`` steps of an episode (default: the oldest history
offset, 1 s) has no history of plans yet, and in highway-env those are the spawn transient, where
every vehicle starts at an arbitrary speed and the expert brakes hard for its gap (the 75 step-0
samples of the test split averaged 4.5 m of L2, ten times the rest). As in the usual
open-loop protocol (nuScenes samples come with their past), they are left out of the headline
figures and reported on their own as ``cold_start``; ``warmup_steps=0`` counts every sample.
Start noise: every sample draws its own (``noise_per="cycle"``), unlike the closed-loop default of
one draw per episode. The samples are independent moments, and one draw shared by the ~10 samples
of an episode leaves each sample's expected figures as they are but correlates their errors (a
draw that makes one sample collide tends to make its neighbours collide too), which widens the
spread of a collision rate made of a handful of events: over proposer seeds 0–4 the shipped model
gave 0.09–0.14 % with one draw per episode and 0–0.09 % with one per sample (docs/design/evaluation.md, "Metrics").
``noise_per`` overrides it.

Where ``DIR/test.npz`` exists, the regenerated targets are checked against it and the
count of mismatches is reported. The diffusion planner is conditioned on the dataset's features
as they are (history = the expert's earlier futures), the usual open-loop protocol.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from services.common import geometry as geo
from services.eval import metrics
from services.eval.collect import SCENARIO_NAMES, ExpertSample, expert_samples
from services.planner.diffusion.features import HISTORY_OFFSETS_STEPS
from services.planner.core import choose, executed_plan, make_proposer
from services.planner.collision import ego_boxes
from services.planner.context import ScoringContext

log = logging.getLogger(__name__)

PLANNERS = ("fts", "diffusion", "diffusion-avg")
#: Horizon name -> 0-based waypoint index (waypoints at 0.5 s … 3 s).
HORIZONS: dict[str, int] = {"1s": 1, "2s": 3, "3s": 5}
#: A regenerated target further than this from the stored one counts as a mismatch.
REGEN_TOLERANCE_M = 1e-3
#: Samples from the first this many steps of an episode have no history yet (module docstring).
WARMUP_STEPS = max(HISTORY_OFFSETS_STEPS)
#: Open loop draws the start noise per sample (module docstring).
OPEN_LOOP_NOISE_PER = "cycle"


class OpenLoopError(ValueError):
    """Bad data directory, meta file or option (one line)."""


# ----------------------------------------------------------------------------- per sample
def l2_at_horizons(plan: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """Distance (m) between ``plan`` and ``target`` (both (6, 2), ego frame) at 1, 2, 3 s."""
    dist = np.linalg.norm(np.asarray(plan, float) - np.asarray(target, float), axis=-1)  # (6,)
    return {name: float(dist[i]) for name, i in HORIZONS.items()}


def collisions_at_horizons(
    plan: np.ndarray,
    agents_future: np.ndarray,
    agents_future_mask: np.ndarray,
    agents_heading_rad: np.ndarray,
    agents_length_m: np.ndarray,
    agents_width_m: np.ndarray,
    ego_length_m: float = 5.0,
    ego_width_m: float = 2.0,
) -> dict[str, bool]:
    """Did the plan's bare ego box touch an agent's true box at any waypoint up to T?

    plan (6, 2); agents_future (A, 6, 2) centres; agents_future_mask (A, 6) (True: present);
    agents_heading_rad (A, 6) or (A,), relative to the ego frame; lengths/widths (A,) metres.
    """
    plan = np.asarray(plan, dtype=float)
    centres = np.asarray(agents_future, dtype=float)
    mask = np.asarray(agents_future_mask).astype(bool)
    if centres.shape[0] == 0:
        return {name: False for name in HORIZONS}
    heading = np.broadcast_to(np.asarray(agents_heading_rad, float).reshape(len(centres), -1), mask.shape)
    length = np.broadcast_to(np.asarray(agents_length_m, float)[:, None], mask.shape)
    width = np.broadcast_to(np.asarray(agents_width_m, float)[:, None], mask.shape)
    agents = geo.box_corners(centres, heading, length, width)  # (A, T, 4, 2)
    ego = ego_boxes(plan[None], ego_length_m, ego_width_m, inflate=False)[0]  # (T, 4, 2)
    hit = (geo.boxes_overlap(ego[None], agents) & mask).any(axis=0)  # (T,)
    return {name: bool(hit[: i + 1].any()) for name, i in HORIZONS.items()}


def plan_comfort_metric(plan: np.ndarray, target: np.ndarray, dt_s: float = 0.5) -> float:
    """The paper's comfort metric of a plan's kinematics against the expert target's."""
    return metrics.comfort_metric(metrics.kinematics_from_waypoints(plan, dt_s), metrics.kinematics_from_waypoints(target, dt_s))


def sample_metrics(plan: np.ndarray, sample: ExpertSample) -> dict:
    """L2, collisions and comfort of one selected plan against one regenerated test sample."""
    agents = sample.features["agents"]  # (12, 9): length, width in columns 6, 7
    ego = sample.scene.ego
    return {
        "l2_m": l2_at_horizons(plan, sample.target),
        "collision": collisions_at_horizons(
            plan, sample.agents_future, sample.agents_future_mask, sample.agents_future_heading_rad,
            agents[:, 6], agents[:, 7], ego.length_m, ego.width_m,
        ),
        "comfort_metric": plan_comfort_metric(plan, sample.target),
    }


# ----------------------------------------------------------------------------- aggregation
class _Totals:
    def __init__(self) -> None:
        self.n = 0
        self.l2 = {k: 0.0 for k in HORIZONS}
        self.coll = {k: 0 for k in HORIZONS}
        self.expert_coll = {k: 0 for k in HORIZONS}
        self.comfort: list[float] = []

    def add(self, m: dict, expert: dict[str, bool]) -> None:
        self.n += 1
        for k in HORIZONS:
            self.l2[k] += m["l2_m"][k]
            self.coll[k] += m["collision"][k]
            self.expert_coll[k] += expert[k]
        if math.isfinite(m["comfort_metric"]):
            self.comfort.append(m["comfort_metric"])

    def report(self) -> dict:
        def with_avg(d: dict[str, float]) -> dict[str, float]:
            return {**d, "avg": float(np.mean(list(d.values())))}

        nan = float("nan")
        n = self.n
        return {
            "samples": n,
            "l2_m": with_avg({k: v / n if n else nan for k, v in self.l2.items()}),
            "collision_rate_pct": with_avg({k: 100.0 * v / n if n else nan for k, v in self.coll.items()}),
            "comfort_metric": float(np.mean(self.comfort)) if self.comfort else nan,
            "expert_collision_rate_pct": with_avg(
                {k: 100.0 * v / n if n else nan for k, v in self.expert_coll.items()}),
        }


# ----------------------------------------------------------------------------- data
def read_test_split(data_dir: str | Path) -> tuple[list[str], list[int]]:
    """(scenarios, test seeds) from ``DIR/meta.json`` as written by ``comdrive collect``."""
    data = Path(data_dir)
    meta_path = data / "meta.json"
    if not data.is_dir():
        raise OpenLoopError(f"--data {data}: not a directory (make one with `comdrive collect --out {data}`)")
    try:
        meta = json.loads(meta_path.read_text())
        scenarios = [str(s) for s in meta["scenarios"]]
        first, last = (int(s) for s in meta["splits"]["test"]["seeds"])
    except OSError:
        raise OpenLoopError(f"{meta_path}: missing (written by `comdrive collect`)") from None
    except (ValueError, KeyError, TypeError):
        raise OpenLoopError(f"{meta_path}: no test split (expected splits.test.seeds [first, last] "
                            "and scenarios)") from None
    unknown = [s for s in scenarios if s not in SCENARIO_NAMES]
    if unknown or not scenarios or last < first:
        raise OpenLoopError(f"{meta_path}: bad scenarios {scenarios} or test seeds [{first}, {last}]")
    return scenarios, list(range(first, last + 1))


def _stored_targets(data: Path) -> dict[tuple[int, int, int], np.ndarray] | None:
    path = data / "test.npz"
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as npz:
            keys = ("scenario", "seed", "step", "target")
            if not all(k in npz.files for k in keys):
                return None
            sc, seed, step, target = (npz[k] for k in keys)
    except Exception as exc:  # unreadable: skip the check, the eval does not need the file
        log.warning("%s: cannot read for the regeneration check (%s)", path, exc)
        return None
    return {(int(a), int(b), int(c)): t for a, b, c, t in zip(sc, seed, step, target)}


# ----------------------------------------------------------------------------- runner
def _check(planner: str, stride: int, warmup_steps: int, mode: str, n_anchors: int) -> None:
    """:class:`OpenLoopError` for an option out of range, naming the flag."""
    if planner not in PLANNERS:
        raise OpenLoopError(f"open loop: unknown planner {planner!r}; valid: {', '.join(PLANNERS)}")
    if stride < 1:
        raise OpenLoopError(f"--stride must be >= 1, got {stride}")
    if warmup_steps < 0:
        raise OpenLoopError(f"--warmup-steps must be >= 0, got {warmup_steps}")
    if planner != "fts" and (mode not in ("ddim", "truncated") or n_anchors < 1):
        raise OpenLoopError(f"--sampler must be ddim or truncated and --n-anchors >= 1, "
                            f"got {mode!r}, {n_anchors}")


def _proposer(planner: str, checkpoint: str | Path | None, n_anchors: int, mode: str,
              noise_scale: float | None, noise_per: str | None, escapes: bool):
    """The proposer ``planner`` runs open loop (the diffusion ones with these sampling options)."""
    if noise_scale is not None and not 0.0 < noise_scale <= 2.0:
        raise OpenLoopError(f"--noise-scale must be in (0, 2], got {noise_scale}")
    if planner == "fts":
        return make_proposer(planner)
    from services.planner.diffusion_proposer import SamplingOptions

    options = SamplingOptions().replace(n_anchors=n_anchors, mode=mode, noise_scale=noise_scale,
                                        noise_per=noise_per or OPEN_LOOP_NOISE_PER, escape_candidates=escapes)
    return make_proposer(planner, options, checkpoint=checkpoint)


def plan_for_sample(proposer, planner: str, sample: ExpertSample) -> np.ndarray:
    """The plan (6, 2) DATS executes for ``sample``: FTS proposes from the scene, a learned
    proposer from the sample's features (the expert's history)."""
    ctx = ScoringContext.from_scene(sample.scene)
    if planner == "fts":
        candidates = proposer.propose(sample.scene, ctx)
    else:
        candidates = proposer.propose_from_features(sample.features, sample.scene, ctx)
    choice = choose(candidates, ctx, proposer)
    return executed_plan(sample.scene, choice.candidates, choice.result.selected, planner == "diffusion-avg")[0]


def _model_variant(proposer, n_anchors: int, mode: str) -> dict:
    """What the report says of a learned proposer: checkpoint, sampler and model switches."""
    info = getattr(proposer.model, "checkpoint_info", {})
    return dict(checkpoint=str(proposer.checkpoint_path), n_anchors=n_anchors, sampler=mode,
                noise_scale=proposer.noise_scale, noise_per=proposer.noise_per,
                escapes=proposer.escape_count > 0, checkpoint_data_hash=info.get("data_hash", ""),
                config={k: v for k, v in proposer.model.config.to_dict().items() if k.startswith("use_")})


def run_open_loop(
    planner: str,
    data_dir: str | Path,
    checkpoint: str | Path | None = None,
    n_anchors: int = 8,
    mode: str = "ddim",
    stride: int = 5,
    progress: Callable[[int, int, int], None] | None = None,
    duration_s: float | None = None,
    warmup_steps: int = WARMUP_STEPS,
    noise_scale: float | None = None,
    noise_per: str | None = None,
    escapes: bool = True,
) -> dict:
    """Open-loop figures of ``planner`` on the test split of ``data_dir`` (see the module doc).

    ``progress(episodes_done, episodes_total, samples_so_far)`` is called before the first
    episode and after every one.
    ``duration_s`` shortens the re-run episodes (for tests: the episode length only truncates,
    so the samples are the first ones of the full episodes). Samples before ``warmup_steps`` go
    to ``cold_start`` only (module docstring). Returns the report dict (``l2_m``, ``collision_rate_pct``, ``comfort_metric``,
    ``samples``, ``planner``, ``variant``, ``per_scenario``, ...).
    """
    _check(planner, stride, warmup_steps, mode, n_anchors)
    data = Path(data_dir)
    scenarios, seeds = read_test_split(data)
    proposer = _proposer(planner, checkpoint, n_anchors, mode, noise_scale, noise_per, escapes)
    stored = _stored_targets(data)

    totals, cold, per_scenario = _Totals(), _Totals(), {s: _Totals() for s in scenarios}
    checked = mismatched = 0
    jobs = [(sc, seed) for seed in seeds for sc in scenarios]  # the collector's order
    t0 = time.perf_counter()
    if progress is not None:
        progress(0, len(jobs), 0)
    for done, (scenario, seed) in enumerate(jobs, start=1):
        proposer.reset()
        for sample in expert_samples(scenario, seed, duration_s, getattr(proposer, "spec", None)):
            if sample.step % stride:
                continue
            if stored is not None:
                ref = stored.get((SCENARIO_NAMES.index(scenario), seed, sample.step))
                checked += 1
                if ref is None or float(np.abs(ref - sample.target).max()) > REGEN_TOLERANCE_M:
                    mismatched += 1
            m = sample_metrics(plan_for_sample(proposer, planner, sample), sample)
            expert = sample_metrics(sample.target, sample)["collision"]
            if sample.step < warmup_steps:
                cold.add(m, expert)
                continue
            totals.add(m, expert)
            per_scenario[scenario].add(m, expert)
        if progress is not None:
            progress(done, len(jobs), totals.n)
    if stored is not None and mismatched:
        log.warning("%d of %d regenerated test samples differ from %s (different simulator "
                    "version?)", mismatched, checked, data / "test.npz")

    variant: dict = {"stride": stride, "warmup_steps": warmup_steps, "data_dir": str(data), "scenarios": scenarios,
                     "test_seeds": [seeds[0], seeds[-1]], "episodes": len(jobs)}
    if planner != "fts":
        variant.update(_model_variant(proposer, n_anchors, mode))
    return {
        "mode": "open_loop",
        "planner": planner,
        "variant": variant,
        **totals.report(),
        "per_scenario": {s: t.report() for s, t in per_scenario.items()},
        "cold_start": cold.report(),
        "regenerated_check": {"checked": checked, "mismatched": mismatched},
        "seconds": time.perf_counter() - t0,
    }


# ----------------------------------------------------------------------------- output
COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("planner", "planner", "s"),
    ("scenario", "scenario", "s"),
    ("samples", "n", "d"),
    ("l2_m.1s", "L2 1s", ".3f"),
    ("l2_m.2s", "L2 2s", ".3f"),
    ("l2_m.3s", "L2 3s", ".3f"),
    ("l2_m.avg", "L2 avg", ".3f"),
    ("collision_rate_pct.1s", "coll% 1s", ".2f"),
    ("collision_rate_pct.2s", "coll% 2s", ".2f"),
    ("collision_rate_pct.3s", "coll% 3s", ".2f"),
    ("collision_rate_pct.avg", "coll% avg", ".2f"),
    ("comfort_metric", "comfort", ".2f"),
    ("expert_collision_rate_pct.3s", "expert coll% 3s", ".2f"),
)


def _describe(report: dict) -> str:
    v = report["variant"]
    text = report["planner"]
    if "sampler" in v:
        text += (f": {v['sampler']}, {v['n_anchors']} anchors, noise {v.get('noise_scale', 1.0):g} per "
                 f"{v.get('noise_per', 'cycle')}, {v['checkpoint']}")
    return text


def format_report(reports: dict | list[dict]) -> str:
    """One or several reports as a table: a row per scenario and one for all, per planner."""
    from services.common.table import table

    reports = [reports] if isinstance(reports, dict) else list(reports)
    v = reports[0]["variant"]
    warmup = v.get("warmup_steps", 0)
    lines = [f"open loop on test seeds {v['test_seeds'][0]}-{v['test_seeds'][1]} of {v['data_dir']}, "
             f"every {v['stride']}th step" + (f" from step {warmup} on" if warmup else "")]
    lines += [f"  {_describe(r)}" for r in reports]
    rows = []
    for r in reports:
        rows += [{"planner": r["planner"], "scenario": s, **sub} for s, sub in r["per_scenario"].items()]
        rows.append({**r, "scenario": "all"})
        if r.get("cold_start", {}).get("samples"):
            rows.append({**r["cold_start"], "planner": r["planner"], "scenario": f"cold (<{warmup})"})
    return "\n".join(lines) + "\n" + table(rows, COLUMNS)


def print_table(reports: dict | list[dict]) -> None:
    """Print :func:`format_report` (what ``comdrive open-loop`` shows)."""
    print(format_report(reports))
