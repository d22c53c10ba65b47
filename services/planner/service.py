"""Planner service (`comdrive planner`): the real-time 10 Hz loop on the bus.

Consumes ``sim/scene`` (latest value only: a late scene is superseded, never queued) and
``style/weights`` (queued, applied through :class:`StyleGate`); publishes
``planner/control`` and ``planner/plan``; answers ``planner/weights`` with the weights in
force. It never waits on the style service: a missing, slow or dead style stream only means
base weights after the TTL.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time

from services.common import bus as busmod
from services.common.messages import Control, SceneState
from services.common.wire import PlanMessage, WeightsInForce, WeightUpdate
from services.planner.core import PlanningCycle, add_diffusion_arguments, diffusion_options, make_proposer
from services.planner.style_gate import DEFAULT_TTL_S, StyleGate

log = logging.getLogger(__name__)

PLANNERS = ("fts", "diffusion", "diffusion-avg")


class PlannerService:
    def __init__(self, bus: busmod.Bus, cycle: PlanningCycle, planner_name: str, ttl_s: float) -> None:
        self.bus = bus
        self.cycle = cycle
        self.planner_name = planner_name
        self.gate = StyleGate(ttl_s)
        self._gate_lock = threading.Lock()
        self.scenes = bus.latest(bus.topic_key("sim/scene"), SceneState)
        self.updates = bus.queue(bus.topic_key("style/weights"), WeightUpdate, maxsize=16)
        self.control_pub = bus.publisher(bus.topic_key("planner/control"), Control)
        self.plan_pub = bus.publisher(bus.topic_key("planner/plan"), PlanMessage)
        self.weights_q = bus.queryable(bus.topic_key("planner/weights"), self._weights_in_force)
        self.stop = threading.Event()
        self._now_s = 0.0
        self._last: tuple[int, float, Control] | None = None  # (step, sim time, control)
        self.cycles = 0

    def _weights_in_force(self) -> WeightsInForce:
        with self._gate_lock:
            return WeightsInForce(
                weights=dict(self.gate.weights),
                style=self.gate.style or "",
                seq=self.gate.seq,
                age_s=self.gate.age_s(self._now_s),
            )

    def _apply_updates(self, now_s: float) -> None:
        for update in self.updates.drain():
            with self._gate_lock:
                self.gate.apply(update, now_s)

    def handle(self, scene: SceneState) -> None:
        start = time.perf_counter()
        if self._last is not None and scene.step == self._last[0] and scene.sim_time_s == self._last[1]:
            self.control_pub.put(self._last[2])  # a re-sent scene: answer again, plan once
            return
        if scene.step == 0 or (self._last is not None and scene.sim_time_s < self._last[1]):
            self.cycle.reset()  # new episode
            with self._gate_lock:
                self.gate.reset()
        self._now_s = scene.sim_time_s
        self._apply_updates(scene.sim_time_s)
        with self._gate_lock:
            self.gate.tick(scene.sim_time_s)
            weights, style = dict(self.gate.weights), self.gate.style
        result = self.cycle.run(scene, weights, style)
        self.control_pub.put(result.control)
        latency_ms = (time.perf_counter() - start) * 1000.0
        self._last = (scene.step, scene.sim_time_s, result.control)
        self.cycles += 1
        self.plan_pub.put(
            PlanMessage(
                step=scene.step,
                sim_time_s=scene.sim_time_s,
                candidates=[[(float(x), float(y)) for x, y in c] for c in result.candidates],
                costs=result.result.as_lists(),
                selected=int(result.result.selected),
                weights=weights,
                style=style or "",
                cycle_latency_ms=latency_ms,
                planner=self.planner_name,
                fallback_count=int(self.cycle.proposer.fallback_count),
                escape_count=int(self.cycle.proposer.escape_count),
                back_off=result.back_off,
            )
        )

    def run(self) -> int:
        while not self.stop.is_set():
            scene = self.scenes.wait(timeout_s=0.1)
            if scene is None:
                self._apply_updates(self._now_s)
                continue
            self.handle(scene)
        log.info("planner stopping after %d cycles; dropped: %s", self.cycles, self.bus.dropped())
        return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--planner", default="fts", choices=PLANNERS)
    parser.add_argument("--checkpoint", default=None, help="diffusion checkpoint (default: shipped)")
    parser.add_argument("--n-anchors", type=int, default=8, help="diffusion candidates")
    parser.add_argument("--sampler", choices=("ddim", "truncated"), default="ddim")
    add_diffusion_arguments(parser)
    parser.add_argument("--weights-ttl-s", type=float, default=DEFAULT_TTL_S,
                        help="back to base weights after this long without an update (sim s)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the sim shares the CPU)")
    busmod.add_bus_arguments(parser)


def build_cycle(args: argparse.Namespace) -> PlanningCycle:
    options = {}
    if args.planner.startswith("diffusion"):
        import torch

        torch.set_num_threads(max(args.threads, 1))
        options = {"checkpoint": args.checkpoint, "n_anchors": args.n_anchors, "mode": args.sampler,
                   "threads": args.threads, **diffusion_options(args)}
    proposer = make_proposer(args.planner, **options)
    return PlanningCycle(proposer, average_candidates=args.planner == "diffusion-avg")


def run(args: argparse.Namespace) -> int:
    if args.weights_ttl_s <= 0:
        raise SystemExit("comdrive planner: --weights-ttl-s must be positive")
    try:
        cycle = build_cycle(args)  # load the model before joining the bus
    except ValueError as exc:  # CheckpointError (a bad or tampered checkpoint), bad options
        raise SystemExit(f"comdrive planner: {exc}") from None
    return busmod.run_service(
        args, "planner", lambda bus: PlannerService(bus, cycle, args.planner, args.weights_ttl_s)
    )
