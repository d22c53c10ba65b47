"""Real-time planning: the control decoupled from the planning cycle (no bus here).

In real-time mode the planner service answers every scene at once with a control from the
tracker following the latest selected plan, while propose + score run in a worker thread on the
newest scene (``service.py``). This module holds the pieces of that split that need no bus:

* :class:`HeldPlan` — the selected plan of the newest finished cycle, with the pose, time and
  episode of the scene it was made for;
* :func:`shift_plan` — that plan moved to a later scene: sampled ``age`` seconds further along
  its own time axis and expressed in the later ego frame;
* :func:`realtime_control` — the control for a scene: the held plan shifted and tracked, or,
  with no plan of this episode yet, easing off along the lane, and with one older than
  ``max_age_s`` (a fault), braking along the lane at the stale profile's deceleration at once
  (``fts.SAFETY_PROFILES``; the tracker's jerk limit does not hold a fault's braking back);
* :class:`Degrader` — which sampler setting the worker runs: DDIM-10 × 8 while its cycles fit the
  budget, truncated-2 × 8 and then × 4 when they do not, and back up once the faster level's
  measured cost says the slower one would fit again.

Lockstep mode does not use any of this: the service runs the whole cycle on every scene, so a
lockstep stack stays equal to the in-process evaluation.
"""

from __future__ import annotations

import collections
import dataclasses
import time

import numpy as np

from services.common import geometry as geo
from services.common.contract.scene import Control, SceneState
from services.planner import fts
from services.planner.context import ScoringContext
from services.planner.tracker import TrackerConfig, track

#: A plan older than this (sim seconds between its scene and the current one) is a fault.
DEFAULT_MAX_PLAN_AGE_S = 0.5
#: Fallback before the first plan of an episode (easing off) and for a stale plan (braking).
WAIT_PROFILE = "keep_ease"
STALE_PROFILE = "keep_brake"


@dataclasses.dataclass(frozen=True)
class HeldPlan:
    """The selected plan of one finished planning cycle."""

    plan: np.ndarray  # (6, 2) ego frame of the scene it was made for, metres, 0.5 s apart
    episode_id: str  # of that scene
    step: int
    sim_time_s: float
    pose: tuple[float, float, float]  # (x_m, y_m, heading_rad) of the ego in that scene, world frame
    back_off: bool = False  # a back-off plan: tracked in reverse
    sampler: str = ""

    @classmethod
    def from_cycle(cls, scene: SceneState, plan: np.ndarray, back_off: bool = False, sampler: str = "") -> HeldPlan:
        ego = scene.ego
        return cls(np.array(plan, dtype=float), scene.episode_id, scene.step, scene.sim_time_s,
                   (ego.x_m, ego.y_m, ego.heading_rad), back_off, sampler)

    def age_s(self, scene: SceneState) -> float:
        return scene.sim_time_s - self.sim_time_s

    def belongs_to(self, scene: SceneState) -> bool:
        """Made for an earlier (or the same) scene of ``scene``'s episode."""
        return self.episode_id == scene.episode_id and self.step <= scene.step


def shift_plan(held: HeldPlan, scene: SceneState, dt_s: float = 0.5) -> np.ndarray:
    """``held.plan`` as seen from ``scene``: (6, 2) in ``scene``'s ego frame, waypoint k at
    ``age + k·dt_s`` on the plan's own time axis (age = the plan's age in sim time). Beyond the
    plan's horizon the last segment is extended at its own velocity. Age 0 in the same scene
    returns the plan itself."""
    age = held.age_s(scene)
    if age <= 0.0 and held.step == scene.step:
        return held.plan
    full = geo.with_origin(held.plan[None])[0]  # (7, 2): the plan's time 0 is its own scene
    times = dt_s * np.arange(full.shape[0])
    want = age + dt_s * np.arange(1, held.plan.shape[0] + 1)
    pts = np.stack([np.interp(want, times, full[:, 0]), np.interp(want, times, full[:, 1])], axis=-1)
    beyond = want > times[-1]
    if beyond.any():
        velocity = (full[-1] - full[-2]) / dt_s
        pts[beyond] = full[-1] + (want[beyond] - times[-1])[:, None] * velocity
    world = geo.ego_to_world(pts, np.array(held.pose[:2]), held.pose[2])
    ego = scene.ego
    return geo.world_to_ego(world, np.array([ego.x_m, ego.y_m]), ego.heading_rad)


def fallback_plan(scene: SceneState, profile: str) -> np.ndarray:
    """The FTS braking member ``profile`` (lane keeping, ``fts.SAFETY_PROFILES``) for ``scene``, (6, 2)."""
    members = [p for p in fts.SAFETY_PROFILES if p[0] == profile]
    ctx = ScoringContext.from_scene(scene)
    return fts.propose(ctx, scene.ego.speed_mps, lane_width_m=fts.ego_lane_width(scene), profiles=tuple(members))[0]


@dataclasses.dataclass(frozen=True)
class RealtimeControl:
    control: Control
    plan: np.ndarray  # (6, 2) what was tracked, ego frame of the scene
    plan_age_s: float  # age of the held plan followed (or found stale); -1 when there was none
    stale: bool  # braking along the fallback: no plan of this episode yet, or one too old
    missing: bool  # of those: no plan of this episode yet


def realtime_control(scene: SceneState, held: HeldPlan | None, max_age_s: float = DEFAULT_MAX_PLAN_AGE_S,
                     config: TrackerConfig | None = None) -> RealtimeControl:
    """The control answering ``scene`` from the newest finished plan (module docstring)."""
    cfg = config or TrackerConfig()
    usable = held is not None and held.belongs_to(scene)
    age = held.age_s(scene) if usable else -1.0
    reverse = False
    if usable and age <= max_age_s + 1e-9:
        plan, stale, missing = shift_plan(held, scene), False, False
        reverse = held.back_off
    else:
        missing = not usable
        plan = fallback_plan(scene, WAIT_PROFILE if missing else STALE_PROFILE)
        stale = True
    # a stale plan is a fault: its braking member is not held back by the jerk limit (the profile
    # sits at the tracker's hard-brake bound, where rounding alone decided whether it was)
    accel_now = None if stale and not missing else scene.ego.accel_mps2
    control = track(plan, scene.ego.speed_mps, step=scene.step, config=cfg, accel_now_mps2=accel_now,
                    yaw_rate_now_radps=scene.ego.yaw_rate_radps, reverse=reverse)
    if stale or age > 0.0:
        control = Control(step=control.step, accel_mps2=control.accel_mps2, steering_rad=control.steering_rad,
                          plan_age_s=max(age, 0.0), stale_plan=stale)
    return RealtimeControl(control, plan, age, stale, missing)


# ------------------------------------------------------------------------------ degradation
#: Sampler levels, slowest (best) first: (mode, n_anchors). DDIM-10 × 8 is the paper's setting.
LEVELS: tuple[tuple[str, int], ...] = (("ddim", 8), ("truncated", 8), ("truncated", 4))


def level_name(mode: str, n_anchors: int) -> str:
    steps = {"ddim": 10, "truncated": 2}.get(mode)
    return f"{mode}-{steps}x{n_anchors}" if steps else f"{mode}x{n_anchors}"


class Degrader:
    """Picks the sampler level from measured cycle times (wall clock, ms).

    Down one level when the median of the last ``window`` cycles exceeds ``budget_ms`` (the
    worker cannot keep the sim's rate), after at least ``dwell_s`` at the level. The first full
    window after a step down measures how much faster the new level runs than the one left, on
    the same machine state (``ratio``); up again when this level's median times that ratio fits
    ``up_fraction`` of the budget, after ``dwell_s``. A step up that had to be taken back within
    twice its wait doubles the wait before the next one (up to ``max_up_dwell_s``): on a machine
    whose speed swings, the slower sampler is retried ever more rarely instead of every few
    seconds. ``levels`` slowest (best) first; the first is where it starts (the configured sampler).
    """

    def __init__(self, levels: tuple[tuple[str, int], ...] = LEVELS, budget_ms: float = 80.0,
                 window: int = 10, dwell_s: float = 2.0, up_fraction: float = 0.7,
                 max_up_dwell_s: float = 60.0, clock=time.monotonic) -> None:
        if not levels:
            raise ValueError("Degrader needs at least one level")
        self.levels = tuple(levels)
        self.budget_ms = budget_ms
        self.window = window
        self.dwell_s = dwell_s
        self.up_fraction = up_fraction
        self.max_up_dwell_s = max_up_dwell_s
        self.up_dwell_s = dwell_s
        self._last_up: float | None = None
        self.level = 0
        self._clock = clock
        self._since = clock()
        self._recent: collections.deque[float] = collections.deque(maxlen=window)
        self.ratio: dict[int, float] = {}  # level L -> median at L / median at L + 1, measured
        self._left: tuple[int, float] | None = None  # (level, its median) just stepped down from
        self.changes: list[tuple[float, str, str]] = []  # (clock, from, to), in order

    @property
    def name(self) -> str:
        return level_name(*self.levels[self.level])

    @property
    def setting(self) -> tuple[str, int]:
        return self.levels[self.level]

    @property
    def degraded(self) -> bool:
        return self.level > 0

    def observe(self, cycle_ms: float) -> tuple[str, int] | None:
        """Record one cycle's time; the new (mode, n_anchors) when the level changes, else None."""
        self._recent.append(float(cycle_ms))
        if len(self._recent) < self.window:
            return None
        median = float(np.median(self._recent))
        if self._left is not None:
            level, left_median = self._left
            self.ratio[level] = left_median / max(median, 1e-6)
            self._left = None
        now = self._clock()
        if now - self._since < self.dwell_s:
            return None
        if median > self.budget_ms and self.level + 1 < len(self.levels):
            if self._last_up is not None and now - self._last_up < 2.0 * self.up_dwell_s:
                self.up_dwell_s = min(2.0 * self.up_dwell_s, self.max_up_dwell_s)  # that step up failed
            self._left = (self.level, median)
            return self._move(self.level + 1)
        ratio = self.ratio.get(self.level - 1)
        if self.level > 0 and ratio is not None and now - self._since >= self.up_dwell_s \
                and median * ratio <= self.up_fraction * self.budget_ms:
            self._last_up = now
            return self._move(self.level - 1)
        return None

    def _move(self, level: int) -> tuple[str, int]:
        old = self.name
        self.level = level
        self._since = self._clock()
        self._recent.clear()
        self.changes.append((self._since, old, self.name))
        return self.levels[level]


def degrade_levels(mode: str, n_anchors: int, truncated_available: bool) -> tuple[tuple[str, int], ...]:
    """The levels a proposer configured with (``mode``, ``n_anchors``) may use: it, then the
    faster ones of :data:`LEVELS` (never more candidates than configured; the truncated sampler
    only where the checkpoint has its anchors)."""
    order = [lv for lv in LEVELS if truncated_available or lv[0] != "truncated"]
    start = (mode, n_anchors)
    if start in order:
        faster = order[order.index(start) + 1:]
    else:
        faster = [lv for lv in order if lv[1] <= n_anchors and (lv[0] != mode or lv[1] < n_anchors)
                  and (mode == "ddim" or lv[0] == "truncated")]
    return (start, *faster)
