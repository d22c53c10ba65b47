"""Planner service (`comdrive planner`): the real-time 10 Hz loop on the bus.

Consumes ``sim/scene`` (latest value only: a late scene is superseded, never queued) and
``style/weights`` (queued, applied through :class:`StyleGate`); publishes
``planner/control`` and ``planner/plan``; answers ``planner/weights`` with the weights in
force. It never waits on the style service: a missing, slow or dead style stream only means
base weights after the TTL.

Lockstep (``--mode lockstep``, the default): every scene runs the whole planning cycle before
its control goes out, exactly as the in-process evaluation does.

Real time (``--mode realtime``): the control is decoupled from planning. Every scene is answered
at once, on the scene subscription's own callback thread as it is decoded (no hand-off to the main
thread; ``Bus.inline``), with the tracker following the latest selected plan shifted to that scene's
time (``planner.realtime``), while a worker thread runs propose + score on the newest scene
(older ones are superseded, never queued) and publishes ``planner/plan``. A plan older than
``--max-plan-age-s`` is a fault: the control brakes along the lane and says so
(``Control.stale_plan``; the sim counts it). When the diffusion sampler's cycles do not fit the
budget the worker steps down to faster settings (truncated-2 × 8, then × 4) and back up when the
slower one would fit again (``realtime.Degrader``); each plan message names its setting.
"""

from __future__ import annotations

import argparse
import gc
import logging
import os
import sys
import threading
import time

import msgspec

from services.common import bus as busmod
from services.common import cpu
from services.common.contract.scene import Control, EpisodeTracker, SceneState
from services.common.contract.plan import PlanMessage, WeightsInForce
from services.planner import realtime
from services.planner.core import CycleResult, PlanningCycle, make_proposer
from services.planner.sampling_args import add_diffusion_arguments, sampling_options
from services.planner.style_gate import DEFAULT_TTL_S, StyleGate
from services.common.keyexprs import PLANNER_CONTROL, PLANNER_PLAN, PLANNER_WEIGHTS, SIM_SCENE, STYLE_WEIGHTS

log = logging.getLogger(__name__)

PLANNERS = ("fts", "diffusion", "diffusion-avg")


def _answering(control: Control, scene: SceneState) -> Control:
    """``control`` stamped with the episode of the scene it answers."""
    return msgspec.structs.replace(control, episode_id=scene.episode_id)


class PlannerService:
    def __init__(self, bus: busmod.Bus, cycle: PlanningCycle, planner_name: str, ttl_s: float,
                 mode: str = "lockstep", max_plan_age_s: float = realtime.DEFAULT_MAX_PLAN_AGE_S,
                 degrader: realtime.Degrader | None = None, worker_nice: int = 0) -> None:
        self.bus = bus
        self.cycle = cycle
        self.planner_name = planner_name
        self.mode = mode
        self.max_plan_age_s = max_plan_age_s
        self.degrader = degrader
        self.worker_nice = worker_nice
        self._held: realtime.HeldPlan | None = None  # newest finished plan (real time)
        self._held_lock = threading.Lock()
        self._work = threading.Condition(threading.Lock())
        self._newest: SceneState | None = None  # newest scene not yet planned (real time)
        self.stale_controls = 0
        self.gate = StyleGate(ttl_s)
        self._gate_lock = threading.Lock()
        self.updates = bus.queue(STYLE_WEIGHTS, maxsize=16)
        self.control_pub = bus.publisher(PLANNER_CONTROL)
        self.plan_pub = bus.publisher(PLANNER_PLAN)
        self.weights_q = bus.queryable(PLANNER_WEIGHTS, self._weights_in_force)
        self.stop = threading.Event()
        self._now_s = 0.0  # sim time of the newest scene; written and read under the gate lock
        self._last: tuple[str, int, float, Control] | None = None  # (episode, step, sim time, control)
        self.episodes = EpisodeTracker()  # of the scenes answered
        self.cycles = 0
        # Lockstep: run() reads the newest scene. Real time: each scene is answered on its
        # subscription's callback thread as it is decoded, with no hand-off to the main thread
        # (declared last: a scene may arrive at once).
        self.scenes: busmod.Latest[SceneState] | None = None
        self.scene_handler: busmod.InlineSubscription[SceneState] | None = None
        if mode == "realtime":
            self.scene_handler = bus.inline(SIM_SCENE, self.handle)
        else:
            self.scenes = bus.latest(SIM_SCENE)

    def _weights_in_force(self) -> WeightsInForce:
        with self._gate_lock:
            return WeightsInForce(
                weights=dict(self.gate.weights),
                style=self.gate.style or "",
                seq=self.gate.seq,
                age_s=self.gate.age_s(self._now_s),
            )

    def _apply_updates(self) -> None:
        """The queued weight updates, at the newest scene's sim time. In real time two threads
        call this; the gate lock keeps the updates in order and each one after any reset of the
        scene it is timed by."""
        with self._gate_lock:
            for update in self.updates.drain():
                self.gate.apply(update, self._now_s)

    def handle(self, scene: SceneState) -> None:
        start = time.perf_counter()
        last = self._last
        if last is not None and (scene.episode_id, scene.step, scene.sim_time_s) == last[:3]:
            self.control_pub.put(last[3])  # a re-sent scene: answer again, plan once
            return
        new_episode = self.episodes.is_new(scene)
        if new_episode:
            if self.mode == "realtime":  # the worker resets the cycle itself, between two of its runs
                with self._held_lock:
                    self._held = None
            else:
                self.cycle.reset()
        with self._gate_lock:
            if new_episode:
                self.gate.reset()
            self._now_s = scene.sim_time_s
        self._apply_updates()
        with self._gate_lock:
            self.gate.tick(scene.sim_time_s)
            weights, style = dict(self.gate.weights), self.gate.style
        if self.mode == "realtime":
            self._answer_now(scene)
            return
        result = self.cycle.run(scene, weights, style)
        control = _answering(result.control, scene)
        self.control_pub.put(control)
        latency_ms = (time.perf_counter() - start) * 1000.0
        self._last = (scene.episode_id, scene.step, scene.sim_time_s, control)
        self.cycles += 1
        self._publish_plan(scene, result, weights, style, latency_ms)

    def _publish_plan(self, scene: SceneState, result: CycleResult, weights: dict, style: str | None,
                      latency_ms: float) -> None:
        proposer = self.cycle.proposer
        mode = getattr(proposer, "mode", None)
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
                fallback_count=int(proposer.fallback_count),
                escape_count=int(proposer.escape_count),
                back_off=result.back_off,
                sampler=realtime.level_name(mode, proposer.n_anchors) if mode else "",
                degraded=self.degrader is not None and self.degrader.degraded,
                target_speed_mps=result.result.target_speed_mps,
                refused=self.refused(),
            )
        )

    def refused(self) -> dict[str, int]:
        """What this planner turned away so far: weight updates by the gate's code, and samples
        that failed to decode by topic and kind (an evicted sample is no refusal)."""
        with self._gate_lock:
            out = dict(self.gate.rejected)
        for topic, sub in (("style/weights", self.updates), ("sim/scene", self.scenes or self.scene_handler)):
            for kind, n in (sub.dropped if sub is not None else {}).items():
                if kind != "overflow":
                    out[f"{topic} {kind}"] = n
        return out

    # ------------------------------------------------------------------ real time
    def _answer_now(self, scene: SceneState) -> None:
        """Real time: the control for ``scene`` from the newest finished plan, at once; the scene
        goes to the planning worker (replacing one it has not started on)."""
        with self._work:
            self._newest = scene
            self._work.notify()
        with self._held_lock:
            held = self._held
        answer = realtime.realtime_control(scene, held, self.max_plan_age_s, self.cycle.tracker)
        control = _answering(answer.control, scene)
        self.control_pub.put(control)
        self._last = (scene.episode_id, scene.step, scene.sim_time_s, control)
        if answer.stale:
            self.stale_controls += 1
            if not answer.missing and self.stale_controls == 1:
                log.warning("plan %.2f s old at step %d (bound %.2f s): braking along the lane",
                            answer.plan_age_s, scene.step, self.max_plan_age_s)

    def _plan_worker(self) -> None:
        """Real time: propose + score (+ track, for the history) on the newest scene, over and over.
        It runs ``worker_nice`` nicer than the control thread (Linux niceness is per thread): the
        answer to a scene comes first, the next plan after it."""
        if self.worker_nice:
            try:
                tid = threading.get_native_id()
                os.setpriority(os.PRIO_PROCESS, tid, min(os.getpriority(os.PRIO_PROCESS, tid) + self.worker_nice, 19))
            except OSError as exc:
                log.warning("could not lower the planning worker's priority: %s", exc)
        episodes = EpisodeTracker()  # of the scenes this worker planned
        while not self.stop.is_set():
            with self._work:
                self._work.wait_for(lambda: self._newest is not None or self.stop.is_set(), 0.1)
                scene, self._newest = self._newest, None
            if scene is None:
                continue
            if episodes.is_new(scene):
                self.cycle.reset()  # no history from the last episode
            with self._gate_lock:
                weights, style = dict(self.gate.weights), self.gate.style
            start = time.perf_counter()
            result = self.cycle.run(scene, weights, style)
            latency_ms = (time.perf_counter() - start) * 1000.0
            sampler = self.degrader.name if self.degrader is not None else ""
            with self._held_lock:
                self._held = realtime.HeldPlan.from_cycle(scene, result.plan, result.back_off, sampler)
            self.cycles += 1
            self._publish_plan(scene, result, weights, style, latency_ms)
            if self.degrader is not None:
                before = self.degrader.level
                change = self.degrader.observe(latency_ms)
                if change is not None:
                    old, new = self.degrader.changes[-1][1:]
                    why = "its cycles are over" if self.degrader.level > before else "the slower one fits"
                    log.warning("sampler %s -> %s (%s the %.0f ms budget)", old, new, why, self.degrader.budget_ms)
                    self.cycle.proposer.mode, self.cycle.proposer.n_anchors = change

    def run(self) -> int:
        worker = None
        if self.mode == "realtime":
            # the worker holds the GIL through the scorer's Python; hand it over every 1 ms, not 5,
            # so that a scene is answered within about a millisecond of arriving
            sys.setswitchinterval(0.001)
            worker = threading.Thread(target=self._plan_worker, name="planner-worker", daemon=True)
            worker.start()
        try:
            while not self.stop.is_set():
                if self.scenes is None:  # real time: the scenes are answered as they arrive
                    self.stop.wait(0.1)
                    self._apply_updates()
                    continue
                scene = self.scenes.wait(timeout_s=0.1)
                if scene is None:
                    self._apply_updates()
                    continue
                self.handle(scene)
        finally:
            self.stop.set()
            if worker is not None:
                with self._work:
                    self._work.notify_all()
                worker.join(5.0)
        errors = self.scene_handler.handler_errors if self.scene_handler is not None else 0
        log.info("planner stopping after %d cycles (%d stale-plan controls, %d scene handler errors); dropped: %s",
                 self.cycles, self.stale_controls, errors, self.bus.dropped())
        return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--planner", default="fts", choices=PLANNERS)
    parser.add_argument("--checkpoint", default=None, help="diffusion checkpoint (default: shipped)")
    add_diffusion_arguments(parser)
    parser.add_argument("--weights-ttl-s", type=float, default=DEFAULT_TTL_S,
                        help="back to base weights after this long without an update (sim s)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the sim shares the CPU)")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                        help="realtime: control at once from the latest plan, planning in a worker")
    parser.add_argument("--max-plan-age-s", type=float, default=realtime.DEFAULT_MAX_PLAN_AGE_S,
                        help="real time: a plan older than this is a fault (brake along the lane)")
    parser.add_argument("--cycle-budget-ms", type=float, default=80.0,
                        help="real time: median cycle above this steps the diffusion sampler down")
    parser.add_argument("--no-degrade", action="store_true",
                        help="real time: keep the configured diffusion sampler however slow it runs")
    parser.add_argument("--worker-nice", type=int, default=0,
                        help="real time: niceness of the planning worker thread above the control thread "
                             "(a descheduled worker holding the GIL also stalls the control thread: 0 by default)")
    cpu.add_arguments(parser)
    busmod.add_bus_arguments(parser)


def build_cycle(args: argparse.Namespace) -> PlanningCycle:
    options = {}
    if args.planner.startswith("diffusion"):
        import torch

        torch.set_num_threads(max(args.threads, 1))
        options = {"checkpoint": args.checkpoint, "threads": args.threads, "options": sampling_options(args)}
    proposer = make_proposer(args.planner, **options)
    return PlanningCycle(proposer, average_candidates=args.planner == "diffusion-avg")


def run(args: argparse.Namespace) -> int:
    cpu.apply_from_args(args, "planner")  # before anything starts a thread (deploy/stack.toml)
    if args.weights_ttl_s <= 0:
        raise SystemExit("comdrive planner: --weights-ttl-s must be positive")
    try:
        cycle = build_cycle(args)  # load the model before joining the bus
    except ValueError as exc:  # CheckpointError (a bad or tampered checkpoint), bad options
        raise SystemExit(f"comdrive planner: {exc}") from None
    if args.max_plan_age_s <= 0 or args.cycle_budget_ms <= 0:
        raise SystemExit("comdrive planner: --max-plan-age-s and --cycle-budget-ms must be positive")
    # Everything loaded so far (torch, the model, highway-env) lives as long as the process: out of
    # the collector's way, so that a full collection on the 10 Hz path walks only what the cycles
    # allocate. Unfrozen, the first one came about 1 s into the first episode and held the GIL
    # for ~160 ms: a deadline miss (docs/design/bus.md, "Clock: lockstep and real time").
    gc.collect()
    gc.freeze()
    degrader = None
    proposer = cycle.proposer
    if args.mode == "realtime" and not args.no_degrade and hasattr(proposer, "mode"):
        levels = realtime.degrade_levels(proposer.mode, proposer.n_anchors, bool(proposer.model.anchors_fitted))
        degrader = realtime.Degrader(levels, budget_ms=args.cycle_budget_ms)
    return busmod.run_service(
        args, "planner", lambda bus: PlannerService(bus, cycle, args.planner, args.weights_ttl_s, mode=args.mode,
                                                    max_plan_age_s=args.max_plan_age_s, degrader=degrader,
                                                    worker_nice=max(0, min(args.worker_nice, 19)))
    )
