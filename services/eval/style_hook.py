"""The style stream inside the in-process evaluation (no bus): same StyleStream, run
synchronously in sim time, its accepted updates applied reset-then-adjust like the planner's
StyleGate does (an update stays in force until the next one or the TTL)."""

from __future__ import annotations

import collections

from services.common.contract.scene import EpisodeTracker, SceneState
from services.planner.style_gate import DEFAULT_TTL_S, StyleGate
from services.sim.adapter import HighwaySim
from services.style.backends import make_backend
from services.style.stream import DEFAULT_MIN_DWELL_S, DEFAULT_SWITCH_AFTER, StyleStream, load_default_examples


class InProcessStyle:
    """A closed_loop StyleHook: every ``period_s`` of sim time ask the backend and wait."""

    def __init__(self, backend_url: str, period_s: float = 5.0, shots: int = 3, ttl_s: float = DEFAULT_TTL_S,
                 switch_after: int = DEFAULT_SWITCH_AFTER, preference: str | None = None,
                 min_dwell_s: float = DEFAULT_MIN_DWELL_S) -> None:
        self.stream = StyleStream(
            make_backend(backend_url), backend_url, period_s=period_s, shots=shots,
            examples=load_default_examples(None), switch_after=switch_after, min_dwell_s=min_dwell_s,
        )
        self.stream.set_preference(preference)
        self.gate = StyleGate(ttl_s)
        self.episodes = EpisodeTracker()
        self.decisions = 0
        self.styles: collections.Counter[str] = collections.Counter()

    def __call__(self, scene: SceneState, sim: HighwaySim) -> tuple[dict[str, float], str | None]:
        if self.episodes.is_new(scene):
            self.stream.reset_clock()
            self.gate.reset()
        now = scene.sim_time_s
        if self.stream.due(now) and self.stream.tick(now, scene, sim.camera_jpeg()):
            self.stream.request.done.wait(self.stream.timeout_s + 1.0)
            result = self.stream.poll()
            if result is not None:
                decision, update = result
                self.decisions += 1
                if update is not None:
                    self.gate.apply(update, now)
                    self.styles[update.style] += 1
        self.gate.tick(now)
        return dict(self.gate.weights), self.gate.style

    def summary(self) -> dict:
        return {
            "style_decisions": self.decisions,
            "style_accepted": self.stream.accepted,
            "style_rejections": dict(self.stream.rejections),
            "style_styles": dict(self.styles),
            "style_ticks_skipped": self.stream.skipped,
            "style_held": self.stream.held,
            "style_switches": self.stream.switches,
        }


__all__ = ["InProcessStyle"]
