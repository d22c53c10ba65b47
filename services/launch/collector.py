"""What `comdrive up` hears on the bus while it runs: every scene, plan, style decision and
episode summary (deduplicated by step), for the summary; and the one-line live status.

Episodes are told apart by the scenes' episode ids, through :class:`EpisodeTracker`
(docs/design/bus.md, "Episodes"); the sim ends them in the order it began them, so the n-th
summary closes the n-th episode seen.
"""

from __future__ import annotations

import collections
import math
import threading
import time

from services.common import bus as busmod
from services.common.contract.plan import PlanMessage
from services.common.contract.scene import EpisodeSummary, EpisodeTracker, SceneState
from services.common.contract.style import StyleDecision, StyleStatus
from services.common.keyexprs import PLANNER_PLAN, SIM_EPISODE, SIM_SCENE, STYLE_DECISION, STYLE_STATUS
from services.common.weights import BASE_WEIGHTS


class Collector:
    """Everything the summary needs, gathered from the bus (deduplicated by step)."""

    def __init__(self, bus: busmod.Bus) -> None:
        self.scenes: dict[tuple[str, int], SceneState] = {}  # (episode id, step)
        self.plans: dict[tuple[str, int], PlanMessage] = {}  # (episode id of the newest scene, step)
        self.decisions: list[StyleDecision] = []
        self.episodes: list[EpisodeSummary] = []
        self._lock = threading.Lock()
        self.latest_scene: SceneState | None = None
        self.latest_style = ""
        self.latest_target_speed = 0.0  # the style's target speed in force (m/s), 0 without a style
        self.latest_sampler = ""  # the planner's sampler setting, "*" appended while degraded
        self.plan_times: collections.deque[float] = collections.deque(maxlen=50)
        self.planner_refused: dict[str, int] = {}  # the newest plan's count (the planner's, since it started)
        self._subs = [
            bus.subscribe(SIM_SCENE, self._on_scene, maxsize=4096),
            bus.subscribe(PLANNER_PLAN, self._on_plan, maxsize=4096),
            bus.subscribe(STYLE_DECISION, self._on_decision),
            bus.subscribe(SIM_EPISODE, self._on_episode),
            bus.subscribe(STYLE_STATUS, self._on_status),
        ]
        self.style_status: StyleStatus | None = None
        self._episodes = EpisodeTracker()  # of the scenes heard
        #: episode id -> wall time of its first scene, in the order the episodes began
        self.first_scene_wall: dict[str, float] = {}
        self.summary_wall: list[float] = []  # wall time each summary came, as ``episodes``
        self.started_wall = time.monotonic()
        self.lost: dict[str, dict] = {}  # optional services that exited, by name
        self._lost_episode: dict[str, str | None] = {}  # the episode each one was lost in

    def note_lost(self, name: str, exit_code: int) -> dict:
        """An optional service exited: when (wall time since the launcher started, and sim
        time and step of the newest scene), with which code."""
        with self._lock:
            scene = self.latest_scene
            entry = {
                "service": name,
                "exit_code": exit_code,
                "wall_s": round(time.monotonic() - self.started_wall, 3),
                "seed": scene.seed if scene is not None else None,
                "sim_time_s": scene.sim_time_s if scene is not None else None,
                "step": scene.step if scene is not None else None,
            }
            if name == "style":  # filled in by the first plan on base weights after the loss
                entry["base_weights_from_sim_time_s"] = None
                entry["base_weights_after_s"] = None
            self.lost[name] = entry
            self._lost_episode[name] = scene.episode_id if scene is not None else None
            return entry

    def _note_base_weights(self, plan: PlanMessage) -> None:
        """After the style service's loss: the first plan of that episode on base weights."""
        entry = self.lost.get("style")
        if entry is None or entry["base_weights_from_sim_time_s"] is not None or entry["sim_time_s"] is None:
            return
        scene = self.latest_scene
        same_episode = scene is not None and scene.episode_id == self._lost_episode.get("style")
        if same_episode and plan.style == "" and plan.weights == BASE_WEIGHTS and plan.sim_time_s >= entry["sim_time_s"]:
            entry["base_weights_from_sim_time_s"] = plan.sim_time_s
            entry["base_weights_after_s"] = round(plan.sim_time_s - entry["sim_time_s"], 3)

    def _on_scene(self, scene: SceneState) -> None:
        with self._lock:
            if self._episodes.is_new(scene):
                self.first_scene_wall.setdefault(scene.episode_id, time.monotonic())
            self.scenes.setdefault((scene.episode_id, scene.step), scene)
            self.latest_scene = scene

    def _on_plan(self, plan: PlanMessage) -> None:
        with self._lock:
            episode = self.latest_scene.episode_id if self.latest_scene is not None else ""
            self.plans.setdefault((episode, plan.step), plan)
            self.plan_times.append(time.monotonic())
            self.latest_style = plan.style
            self.latest_target_speed = plan.target_speed_mps
            self.latest_sampler = plan.sampler + ("*" if plan.degraded else "")
            self.planner_refused = dict(plan.refused)
            self._note_base_weights(plan)

    def _on_decision(self, decision: StyleDecision) -> None:
        with self._lock:
            self.decisions.append(decision)

    def _on_status(self, status: StyleStatus) -> None:
        with self._lock:
            self.style_status = status

    def _on_episode(self, summary: EpisodeSummary) -> None:
        with self._lock:
            self.summary_wall.append(time.monotonic())
            self.episodes.append(summary)

    def take_episode(self, index: int) -> tuple[list[SceneState], list[PlanMessage], float]:
        """The scenes and plans of the ``index``-th episode (0: the first begun; removed from the
        collector) and its wall seconds, first scene to summary (NaN before both came)."""
        with self._lock:
            began = list(self.first_scene_wall)
            if index >= len(began):
                return [], [], math.nan
            episode = began[index]
            scenes = [self.scenes.pop(k) for k in sorted(k for k in self.scenes if k[0] == episode)]
            plans = [self.plans.pop(k) for k in sorted(k for k in self.plans if k[0] == episode)]
            ended = self.summary_wall[index] if index < len(self.summary_wall) else math.nan
        return scenes, plans, ended - self.first_scene_wall[episode]

    def planner_hz(self) -> float:
        with self._lock:
            times = list(self.plan_times)
        if len(times) < 2 or time.monotonic() - times[-1] > 2.0:
            return 0.0
        return (len(times) - 1) / max(times[-1] - times[0], 1e-6)

    def dropped(self) -> int:
        return sum(sum(s.dropped.values()) for s in self._subs)


def status_line(collector: Collector) -> str:
    from services.eval.closed_loop import time_headway_s

    scene = collector.latest_scene
    if scene is None:
        return "waiting for the first scene…"
    thw = time_headway_s(scene)
    style = collector.latest_style or "base"
    if collector.latest_target_speed > 0:
        style += f" (target {collector.latest_target_speed:4.1f} m/s)"
    return (
        f"t={scene.sim_time_s:6.1f}s  v={scene.ego.speed_mps:5.1f} m/s  "
        f"headway={'  — ' if thw != thw else f'{thw:4.1f}'} s  lane={scene.lane_index}"
        f"/{scene.lane_count}  style={style}  "
        f"planner={collector.planner_hz():5.1f} Hz{' ' + collector.latest_sampler if collector.latest_sampler else ''}"
        f"  decisions={len(collector.decisions)}"
        + (f"  REFUSED {sum(collector.planner_refused.values())}" if any(collector.planner_refused.values()) else "")
    )
