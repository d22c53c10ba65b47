"""``DiffusionProposer``: the diffusion planner behind the :class:`~services.planner.core.Proposer`
protocol (``comdrive eval --planner diffusion``, ``comdrive planner --planner diffusion``).

Per cycle::

    history  = its own selected plans from HISTORY_OFFSETS_STEPS (5, 10) steps earlier
    features = featurize(scene, history, checkpoint's FeatureSpec)
    plans    = model.predict(features, n_anchors, mode, generator(seed, scene.seed, scene.step))
             -> (n_anchors, 6, 2) float64, ego frame, metres
    + the start member where the ego stands nearly still and IDM would drive off in its lane
      (``fts.start_members``), an own candidate like the model's: a learned set that has come to
      a stop plans no start by itself (docs/design/scorer.md, "Starting from a standstill");
    + the escapes: a lane change to each side (``fts.ESCAPE_PROFILES``, ``fts.propose_escapes``)
      unless ``escape_candidates=False``, the ``escape_count`` candidates after the model's; the
      scorer takes one only where MOBIL wants that lane change (``scorer.escapes_wanted``,
      ``mobil``). A lane change begun this way is under way (``escape_side``) until the ego is
      in the next lane, while an escape was taken within ``ESCAPE_GRACE_STEPS`` cycles;
    + the FTS braking members (lane keeping at -1.5, -4 and -8 m/s², ``fts.SAFETY_PROFILES``) unless
      ``safety_candidates=False``: the scorer always has a way out when every learned candidate
      collides (docs/design/scorer.md, "Braking fallbacks"). They are the proposer's ``fallback_count`` last candidates, which
      the scorer takes only then; the selected one becomes history like any other plan (so does
      an escape);
    + before a braking fallback is taken, the own candidates' paths driven slower
      (``SLOWER_PACES_MPS2``, ``core.with_slower_paths``) unless ``slower_paths=False``.

History is what the data collector feeds in training (the expert's futures from 5 and 10 steps
back, ``features.HISTORY_OFFSETS_STEPS``), made here from the plans the planning
cycle reports through :meth:`DiffusionProposer.observe_selected`, each with the ego pose and sim
time of the cycle that made it (``featurize`` reprojects and time-shifts them).

The history slots are refreshed every ``HISTORY_HOLD_STEPS`` (5) cycles, not every cycle (sample and
hold): slot i holds the plan of the latest step at most ``offset_i`` steps back that is a multiple
of 5, so it is 5 to 9 (10 to 14) steps old. Refreshed every cycle, the slot fed a different plan
into every cycle's condition (the one selected exactly 5 cycles earlier), so each cycle-to-cycle
change of the selected plan came back 5 cycles later as a change of the condition, and the model's
candidates moved more from one cycle to the next than those of its no-history twin (0.17 vs 0.14 m
per candidate on highway-5-2.5; held: 0.12 m). ``featurize`` still shifts a held plan by its true
age. docs/design/diffusion.md, "Sampling in the planning cycle"; ``history_hold_steps=1`` is the per-cycle refresh.

Start noise, drawn once per episode (``noise_per="episode"``, the default): every cycle of an
episode starts its 8 DDIM runs from the same 8 noise samples (common random numbers). DDIM is
deterministic given its start, so candidate k then moves with the condition (scene, history,
kinematics) alone instead of jumping to a fresh draw every 0.1 s, and the plan DATS takes changes
less from cycle to cycle (docs/design/diffusion.md, "Sampling in the planning cycle"). ``noise_per="cycle"`` draws fresh
noise every cycle (the previous behaviour, ``--noise-per cycle``).

Determinism: the start noise comes from a generator seeded by (proposer seed, episode seed[,
step]) only, so the planner service in a lockstep stack and the in-process evaluation produce
the same candidates for the same scenes (same torch thread count assumed).
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from services.common.contract.scene import EpisodeTracker, SceneState
from services.planner.diffusion.checkpoint import CheckpointError, load_checkpoint
from services.planner.diffusion.features import HISTORY_OFFSETS_STEPS, HistoryPlan, featurize
from services.planner.diffusion.policy import DiffusionPlanner
from services.planner import fts
from services.planner.context import ScoringContext

log = logging.getLogger(__name__)

#: Where the shipped checkpoint lives; ``COMDRIVE_CHECKPOINT`` overrides it.
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "diffusion" / "weights" / "comdrive-diffusion.pt"
CHECKPOINT_ENV = "COMDRIVE_CHECKPOINT"
#: A history slot takes the latest plan made at most this many steps before its offset
#: (a skipped cycle in real-time mode); the time shift in ``featurize`` corrects the gap.
HISTORY_TOLERANCE_STEPS = 2
#: The history slots change every this many cycles (module docstring); 1: every cycle.
HISTORY_HOLD_STEPS = 5
#: An escape lane change under way is let finish (``escape_side``) for at most this many cycles,
#: and as long as an escape was taken within the last ``ESCAPE_GRACE_STEPS`` cycles.
ESCAPE_MAX_STEPS = 60
ESCAPE_GRACE_STEPS = 10
MODES = ("ddim", "truncated")
#: When the start noise is drawn: once per episode (common random numbers) or every cycle.
NOISE_PER = ("episode", "cycle")
DEFAULT_NOISE_PER = "episode"
#: Standard deviation of the start noise (``DiffusionPlanner.predict``'s ``noise_scale``). Half the
#: trained prior's: on the dense highways (10 seeds each) it gave success 0.9 / 0.8 instead of
#: 0.8 / 0.8, plans half as far apart from cycle to cycle, and a selected plan 0.08 m nearer the
#: expert's in open loop (docs/design/diffusion.md, "Sampling in the planning cycle").
DEFAULT_NOISE_SCALE = 0.5
#: Where no own candidate keeps the hard rule, they are offered again this much slower (m/s²,
#: gentlest first) along their own paths before a braking fallback is taken
#: (``core.with_slower_paths``; docs/design/diffusion.md, "Slower paths").
SLOWER_PACES_MPS2: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
TRAIN_HINT = "train one with `comdrive train --data DIR --out FILE.pt` (data from `comdrive collect`)"


def default_checkpoint_path() -> Path:
    """``$COMDRIVE_CHECKPOINT`` if set, else the shipped file."""
    env = os.environ.get(CHECKPOINT_ENV)
    return Path(env) if env else DEFAULT_CHECKPOINT


def load_planner(checkpoint: str | os.PathLike | None = None) -> DiffusionPlanner:
    """Load a checkpoint (default :func:`default_checkpoint_path`); one ``CheckpointError`` line
    naming the path (and how to make one) when it is missing or invalid."""
    path = Path(checkpoint) if checkpoint is not None else default_checkpoint_path()
    if not path.is_file():
        raise CheckpointError(f"diffusion checkpoint not found: {path}; {TRAIN_HINT}, then pass "
                              f"--checkpoint FILE.pt or set {CHECKPOINT_ENV}")
    try:
        return load_checkpoint(path)
    except CheckpointError as exc:
        raise CheckpointError(f"invalid diffusion checkpoint ({exc}); {TRAIN_HINT}") from None


def cycle_seed(seed: int, episode_seed: int, step: int) -> int:
    """Seed of one cycle's start noise: a function of (proposer seed, episode seed, step) only
    (step 0 for every cycle when the noise is drawn once per episode)."""
    mask = (1 << 63) - 1
    entropy = [seed & mask, episode_seed & mask, step & mask]
    return int(np.random.SeedSequence(entropy).generate_state(1, dtype=np.uint64)[0])


@dataclasses.dataclass(frozen=True)
class SamplingOptions:
    """How the diffusion proposer samples, and what it adds to the model's candidates.

    ``n_anchors``: model candidates per cycle. ``mode``: "ddim" (DDIM-10 from noise) or
    "truncated" (2 steps from noised k-means anchors). ``noise_scale``: the start noise's standard
    deviation (a sampling temperature: below 1 the candidates spread less). ``noise_per``:
    "episode" (one start noise for the whole episode) or "cycle" (fresh every cycle).
    ``history_hold_steps``: refresh the history slots every this many cycles (1: every cycle).
    ``safety_candidates``: append the FTS braking members to the model's candidates;
    ``escape_candidates``: the escapes too (they need ``safety_candidates``); ``slower_paths``: the
    own candidates driven slower before a braking fallback (it needs ``safety_candidates``). The
    module docstring says why each default is what it is. Frozen, so hashable: the in-process evaluation caches one
    cycle per (planner, options) in each worker process.
    """

    n_anchors: int = 8
    mode: str = "ddim"
    noise_scale: float = DEFAULT_NOISE_SCALE
    noise_per: str = DEFAULT_NOISE_PER
    history_hold_steps: int = HISTORY_HOLD_STEPS
    safety_candidates: bool = True
    escape_candidates: bool = True
    slower_paths: bool = True

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"diffusion sampler must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not isinstance(self.n_anchors, int) or self.n_anchors < 1:
            raise ValueError(f"n_anchors must be a positive integer, got {self.n_anchors!r}")
        if not isinstance(self.noise_scale, (int, float)) or not 0.0 < self.noise_scale <= 2.0:
            raise ValueError(f"noise scale must be in (0, 2], got {self.noise_scale!r}")
        if self.noise_per not in NOISE_PER:
            raise ValueError(f"noise must be drawn per {' or per '.join(NOISE_PER)}, got {self.noise_per!r}")
        hold = self.history_hold_steps
        if isinstance(hold, bool) or not isinstance(hold, int) or not 1 <= hold <= 50:
            raise ValueError(f"history hold must be a whole number of cycles in [1, 50], got {hold!r}")

    def replace(self, **fields) -> SamplingOptions:
        """These options with ``fields`` changed; a field given as None keeps its value (what a
        command line passes for an option it was not given)."""
        return dataclasses.replace(self, **{k: v for k, v in fields.items() if v is not None})


class DiffusionProposer:
    """Candidates from the diffusion planner (paper §III-B); ``name`` is "diffusion".

    ``checkpoint``: a path (default ``$COMDRIVE_CHECKPOINT``, else the shipped file) or an already
    loaded :class:`DiffusionPlanner`. ``options``: how it samples (:class:`SamplingOptions`,
    default its defaults); any of its fields may also be given as a keyword, overriding
    ``options`` (None: keep). ``threads``: torch intra-op threads, set once here (None: leave
    torch's setting alone). ``reference``: run the eager reference path instead of the fast one
    (same candidates, slower; for benchmarks).
    """

    name = "diffusion"

    def __init__(
        self,
        checkpoint: str | os.PathLike | DiffusionPlanner | None = None,
        options: SamplingOptions | None = None,
        *,
        seed: int = 0,
        threads: int | None = 1,
        reference: bool = False,
        **fields,
    ) -> None:
        options = (options or SamplingOptions()).replace(**fields)
        if threads is not None:
            torch.set_num_threads(max(int(threads), 1))
        if isinstance(checkpoint, DiffusionPlanner):
            self.model = checkpoint.eval()
            self.checkpoint_path = getattr(checkpoint, "checkpoint_info", {}).get("path", "<in memory>")
        else:
            self.model = load_planner(checkpoint)
            self.checkpoint_path = self.model.checkpoint_info["path"]
        if options.mode == "truncated" and not bool(self.model.anchors_fitted):
            raise CheckpointError(f"{self.checkpoint_path}: has no k-means anchors, so the "
                                  "truncated sampler cannot run; use --sampler ddim")
        self.options = options
        self.spec = self.model.config.feature_spec()
        self.n_anchors = options.n_anchors
        self.mode = options.mode
        self.noise_scale = float(options.noise_scale)
        self.noise_per = options.noise_per
        self.history_hold_steps = options.history_hold_steps
        self.seed = int(seed)
        self.reference = reference
        self.safety_candidates = options.safety_candidates
        self.fallback_count = len(fts.SAFETY_PROFILES) if options.safety_candidates else 0
        self.escape_count = len(fts.ESCAPE_PROFILES) if options.safety_candidates and options.escape_candidates else 0
        self.slower_paces_mps2 = SLOWER_PACES_MPS2 if options.safety_candidates and options.slower_paths else ()
        self._plans: dict[int, HistoryPlan] = {}  # step -> the plan selected at that step
        # lane change under way: (side, from lane, step begun, step last taken)
        self._escape: tuple[int, int, int, int] | None = None
        self._n_own = self.n_anchors  # own candidates (the model's + a start member) of the last set
        self._episodes = EpisodeTracker()  # of the scenes proposed for

    # ------------------------------------------------------------------ Proposer protocol
    def reset(self) -> None:
        """Forget the history and any lane change under way (a new episode)."""
        self._plans.clear()
        self._escape = None

    @property
    def start_count(self) -> int:
        """Start members (0 or 1) among the own candidates of the set last proposed."""
        return self._n_own - self.n_anchors

    @property
    def escape_side(self) -> int:
        """Side (-1 / +1, ``fts.ESCAPE_PROFILES``) of the escape lane change under way, 0 if none."""
        return self._escape[0] if self._escape is not None else 0

    def propose(self, scene: SceneState, ctx: ScoringContext | None = None) -> np.ndarray:
        """Candidates (n_anchors [+ a start member + the escapes + the fallbacks], 6, 2) float64,
        ego frame of ``scene``, metres."""
        if self._episodes.is_new(scene):
            self.reset()  # a new episode, whether or not the caller said so
        if self._escape is not None:
            _, lane, begun, taken = self._escape
            if scene.ego_lane != lane or scene.step - begun > ESCAPE_MAX_STEPS \
                    or scene.step - taken > ESCAPE_GRACE_STEPS:
                self._escape = None  # arrived in the next lane, or given up on
        return self.propose_from_features(featurize(scene, self.history_for(scene), self.spec), scene, ctx)

    def observe_selected(self, scene: SceneState, plan: np.ndarray, index: int | None = None) -> None:
        """Remember the executed plan (6, 2), ego frame of ``scene``, with that cycle's pose and time;
        ``index``: which of this cycle's candidates it is (None: none of them)."""
        ego = scene.ego
        self._plans[scene.step] = HistoryPlan(
            np.array(plan, dtype=np.float64), (ego.x_m, ego.y_m, ego.heading_rad), scene.sim_time_s
        )
        self._track_escape(scene, index)
        oldest = scene.step - max(HISTORY_OFFSETS_STEPS) - (self.history_hold_steps - 1) - HISTORY_TOLERANCE_STEPS
        for step in [s for s in self._plans if s < oldest]:
            del self._plans[step]

    # ------------------------------------------------------------------ pieces
    def _track_escape(self, scene: SceneState, index: int | None) -> None:
        """An escape selected (candidate ``index``) begins or continues a lane change to its side.
        One not selected for a cycle or two (its margin touched a car for a moment) is still under
        way: it ends after ``ESCAPE_GRACE_STEPS`` cycles without it, on arrival or after
        ``ESCAPE_MAX_STEPS`` (:meth:`propose`)."""
        k = -1 if index is None else index - self._n_own  # escape k follows the own candidates
        if not 0 <= k < self.escape_count:
            return
        side = fts.ESCAPE_PROFILES[k][1]
        if self._escape is None or self._escape[0] != side:
            self._escape = (side, scene.ego_lane, scene.step, scene.step)
        else:
            self._escape = (*self._escape[:3], scene.step)

    def history_for(self, scene: SceneState) -> list[HistoryPlan | None]:
        """H for this cycle, most recent first: per offset, the plan selected at the latest step at
        most that many steps ago that is a multiple of the hold (module docstring)."""
        out: list[HistoryPlan | None] = []
        for off in HISTORY_OFFSETS_STEPS[: self.spec.n_history]:
            want = scene.step - off
            want -= want % self.history_hold_steps
            found = None
            for step in range(want, want - HISTORY_TOLERANCE_STEPS - 1, -1):
                if step in self._plans:
                    found = self._plans[step]
                    break
            out.append(found)
        return out

    def generator(self, scene: SceneState) -> torch.Generator:
        """The start-noise generator of this cycle: depends on seed and scene.seed only (noise per
        episode), or on scene.step too (noise per cycle)."""
        step = scene.step if self.noise_per == "cycle" else 0
        return torch.Generator().manual_seed(cycle_seed(self.seed, scene.seed, step))

    def propose_from_features(self, features: Mapping[str, np.ndarray], scene: SceneState,
                              ctx: ScoringContext | None = None) -> np.ndarray:
        """Candidates for precomputed ``featurize`` output (the open-loop eval feeds the expert's
        history this way); the noise is still this cycle's (``scene.seed``, ``scene.step``)."""
        predict = self.model.predict_eager_reference if self.reference else self.model.predict
        plans = predict(features, n_anchors=self.n_anchors, mode=self.mode, generator=self.generator(scene),
                        noise_scale=self.noise_scale)
        plans = plans[0].numpy().astype(np.float64)  # (n_anchors, 6, 2)
        self._n_own = len(plans)
        if not self.safety_candidates:
            return plans
        ctx = ctx if ctx is not None else ScoringContext.from_scene(scene)
        speed, width = scene.ego.speed_mps, fts.ego_lane_width(scene)
        start = fts.start_members(ctx, speed, lane_width_m=width)
        self._n_own += len(start)
        added = [start, fts.propose(ctx, speed, lane_width_m=width, profiles=fts.SAFETY_PROFILES)]
        if self.escape_count:
            added.insert(1, fts.propose_escapes(ctx, speed, lane_width_m=width))
        return np.concatenate([plans, *added], axis=0)
