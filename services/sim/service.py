"""Sim service (`comdrive sim`): highway-env on the bus.

Lockstep (default): publish the scene of step k, wait for the control answering step k, then
step. A control that misses its deadline (wall clock) is replaced by the last one and counted;
after ``--fallback-after`` consecutive misses the sim applies a safe fallback instead (hold
the lane, brake smoothly) — a dead planner must not keep the car on its last command.

Real time: step on the wall clock at 10 Hz with the newest control; a step whose control
did not arrive in time counts as a deadline miss. A step the sim itself published late (its
own step took most of the period) still gives the planner ``--answer-grace-s`` to answer and
counts as a sim overrun instead.

Publishes ``sim/scene`` every step, ``sim/camera`` at ``--camera-hz`` (sim time), answers
``sim/camera_latest`` with the newest frame, and ``sim/episode`` at the end of each episode.
"""

from __future__ import annotations

import argparse
import collections
import logging
import math
import threading
import time

import numpy as np

from services.common import bus as busmod
from services.common import cpu
from services.common.geometry import project_to_polyline, world_to_ego
from services.common.contract.scene import Control, EpisodeSummary, SceneState
from services.common.contract.camera import CameraFrame
from services.sim.adapter import HighwaySim
from services.sim.scenarios import ScenarioError, get_scenario
from services.common.keyexprs import PLANNER_CONTROL, SIM_CAMERA, SIM_CAMERA_LATEST, SIM_EPISODE, SIM_SCENE

log = logging.getLogger(__name__)

FALLBACK_DECEL_MPS2 = -2.0


def fallback_control(scene: SceneState) -> Control:
    """Safe fallback: brake smoothly and steer back to the lane centre."""
    steering = 0.0
    if scene.lanes:
        ego = scene.ego
        lane = np.asarray(scene.lanes[scene.ego_lane].centerline)
        local = world_to_ego(lane, np.array([ego.x_m, ego.y_m]), ego.heading_rad)
        _, offset = project_to_polyline(np.zeros(2), local)
        _, ahead = project_to_polyline(np.array([1.0, 0.0]), local)
        heading_err = math.atan(float(ahead - offset))  # lane direction vs ego heading
        steering = float(np.clip(-0.3 * float(offset) - 1.0 * heading_err, -0.3, 0.3))
    accel = FALLBACK_DECEL_MPS2 if scene.ego.speed_mps > 0.5 else -scene.ego.speed_mps
    return Control(step=scene.step, accel_mps2=accel, steering_rad=steering, fallback=True)


class SimService:
    def __init__(self, bus: busmod.Bus, args: argparse.Namespace) -> None:
        self.bus = bus
        self.args = args
        self.scene_pub = bus.publisher(SIM_SCENE)
        self.camera_pub = bus.publisher(SIM_CAMERA)
        self.episode_pub = bus.publisher(SIM_EPISODE)
        self.controls = bus.queue(PLANNER_CONTROL, maxsize=32)
        self._latest_frame: CameraFrame | None = None
        self._frame_lock = threading.Lock()
        self.camera_q = bus.queryable(SIM_CAMERA_LATEST, self._camera_latest)
        self.stop = threading.Event()
        self.refused: collections.Counter[str] = collections.Counter()  # this episode's, by reason
        self._previous_episode_id = ""  # the episode before this one, whose last scene may still be answered

    def _camera_latest(self) -> CameraFrame | None:
        with self._frame_lock:
            return self._latest_frame

    def _publish_camera(self, sim: HighwaySim, scene: SceneState) -> None:
        frame = CameraFrame(
            step=scene.step, sim_time_s=scene.sim_time_s, jpeg=sim.camera_jpeg(), width=560, height=560
        )
        with self._frame_lock:
            self._latest_frame = frame
        self.camera_pub.put(frame)

    def _wait_control(self, scene: SceneState, deadline: float) -> Control | None:
        """The control answering ``scene``, re-publishing it until the deadline."""
        resend_at = time.monotonic() + self.args.resend_s
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= deadline:
                return None
            control = self.controls.get(timeout_s=min(deadline, resend_at) - now)
            if control is not None:
                if self._answers(control, scene):
                    return control
                continue
            if time.monotonic() >= resend_at:
                self.scene_pub.put(scene)
                resend_at = time.monotonic() + self.args.resend_s
        return None

    def _answers(self, control: Control, scene: SceneState) -> bool:
        """Whether ``control`` answers ``scene``; any other is counted and ignored. An answer to
        the previous episode (the planner answers an episode's last scene, which the sim
        publishes and does not wait on) or to an earlier step is late; one for an episode this
        sim never ran, or for a step this episode has not reached, is forged. Only the planner
        may publish controls (the run's access rules, :mod:`services.common.bus.trust`); this is
        the sim's own check behind them."""
        if control.episode_id and control.episode_id != scene.episode_id:
            late = control.episode_id == self._previous_episode_id
            self.refused["control_previous_episode" if late else "control_unknown_episode"] += 1
            return False
        if control.step == scene.step:
            return True
        self.refused["control_ahead" if control.step > scene.step else "control_stale"] += 1
        return False

    def _control_by_tick(self, scene: SceneState, published: float,
                         next_tick: float) -> tuple[Control | None, float, bool]:
        """Real time: the newest control answering ``scene`` by the tick at ``next_tick``
        (monotonic), the time the first one arrived (NaN: none) and whether the sim overran.
        The queue is read at least once and stale answers are skipped. A sim whose own step left
        less than ``--answer-grace-s`` of the period (an overrun) waits that long after
        publishing, so its own lateness is not counted as the planner's deadline miss."""
        deadline = max(next_tick, published + self.args.answer_grace_s)
        control, answered = None, math.nan
        while True:
            until = next_tick if control is not None else deadline
            remaining = until - time.monotonic()
            got = self.controls.get(timeout_s=max(remaining, 0.0))
            if got is not None:
                if self._answers(got, scene):
                    if control is None:
                        answered = time.monotonic()
                    control = got
            elif remaining <= 0:
                return control, answered, deadline > next_tick

    def run_episode(self, seed: int) -> EpisodeSummary:
        args = self.args
        scenario = get_scenario(args.scenario, **({"duration": args.duration} if args.duration else {}))
        sim = HighwaySim(scenario, seed, render=True)
        scene = sim.reset()
        camera_every = max(int(round(1.0 / (args.camera_hz * sim.dt_s))), 1) if args.camera_hz > 0 else 0
        misses = consecutive = stale = overruns = 0
        self.refused = collections.Counter()
        drops_before = collections.Counter(self.controls.dropped)
        control_age_ms: list[float] = []  # scene published -> its control received, per answered step
        plan_age_s: list[float] = []
        last = Control(step=0, accel_mps2=0.0, steering_rad=0.0)
        offroad = False
        reason = "time_limit"
        period = sim.dt_s
        next_tick = time.monotonic()
        log.info("episode %s seed %d (%s)", scenario.name, seed, args.mode)
        try:
            while not self.stop.is_set():
                offroad |= not scene.on_road
                if camera_every and scene.step % camera_every == 0:
                    self._publish_camera(sim, scene)
                self.scene_pub.put(scene)
                published = time.monotonic()
                answered = math.nan
                if sim.done:
                    reason = "crashed" if scene.crashed else ("terminated" if sim.terminated else "time_limit")
                    break
                if args.mode == "lockstep":
                    deadline = time.monotonic() + (
                        args.first_deadline_s if scene.step == 0 else args.deadline_s
                    )
                    control = self._wait_control(scene, deadline)
                    answered = time.monotonic()
                else:
                    next_tick += period
                    control, answered, overrun = self._control_by_tick(scene, published, next_tick)
                    overruns += overrun
                    if next_tick < time.monotonic() - period:  # fell behind: do not burst
                        next_tick = time.monotonic()
                if control is None:
                    misses += 1
                    consecutive += 1
                    log.warning("step %d: no control for the scene by its deadline (miss %d this episode; "
                                "published %.0f ms before the tick)", scene.step, misses,
                                (next_tick - published) * 1000.0 if args.mode != "lockstep" else math.nan)
                    if consecutive >= args.fallback_after:
                        if consecutive == args.fallback_after:
                            log.warning("no control for %d steps: safe fallback", consecutive)
                        control = fallback_control(scene)
                    else:
                        control = last
                else:
                    consecutive = 0
                    last = control
                    control_age_ms.append((answered - published) * 1000.0)
                    plan_age_s.append(control.plan_age_s)
                    stale += control.stale_plan
                scene = sim.step(control)
            else:
                reason = "stopped"
        finally:
            sim.close()
        drops = collections.Counter(self.controls.dropped) - drops_before
        self.refused.update({f"control_{kind}": n for kind, n in drops.items() if kind != "overflow"})
        summary = EpisodeSummary(
            scenario=scenario.name, seed=seed, steps=scene.step, sim_time_s=scene.sim_time_s,
            crashed=scene.crashed, offroad=offroad, deadline_misses=misses, reason=reason,
            control_age_ms=control_age_ms, plan_age_s=plan_age_s, stale_plans=stale,
            sim_overruns=overruns, refused=dict(self.refused),
        )
        self.episode_pub.put(summary)
        self._previous_episode_id = scene.episode_id
        log.info("episode end: %s seed %d, %d steps, %s, %d deadline misses, %d stale-plan controls, "
                 "%d sim overruns", summary.scenario, seed, summary.steps, summary.reason, misses, stale, overruns)
        return summary

    def run(self) -> int:
        args = self.args
        if args.wait_for:
            missing = self.bus.wait_alive(args.wait_for, args.wait_timeout_s)
            if missing:
                log.error("services not alive after %.0f s: %s", args.wait_timeout_s, sorted(missing))
                return 1
        for i in range(args.episodes):
            if self.stop.is_set():
                break
            self.run_episode(args.seed + i)
        return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="highway-4-2.0")
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--duration", type=float, default=None, help="episode length, sim seconds")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--deadline-s", type=float, default=1.0, help="lockstep control deadline (wall)")
    parser.add_argument("--first-deadline-s", type=float, default=10.0, help="deadline of step 0")
    parser.add_argument("--resend-s", type=float, default=0.2, help="re-publish an unanswered scene")
    parser.add_argument("--fallback-after", type=int, default=3, help="misses before the safe fallback")
    parser.add_argument("--answer-grace-s", type=float, default=0.03,
                        help="real time: least wall time a control has after its scene went out (a late sim)")
    parser.add_argument("--camera-hz", type=float, default=1.0)
    parser.add_argument("--wait-for", type=lambda s: [x for x in s.split(",") if x], default=[],
                        help="comma-separated services whose liveliness to await first")
    parser.add_argument("--wait-timeout-s", type=float, default=60.0)
    cpu.add_arguments(parser)
    busmod.add_bus_arguments(parser)


def run(args: argparse.Namespace) -> int:
    cpu.apply_from_args(args, "sim")  # before anything starts a thread (deploy/stack.toml)
    try:  # the same call as run_episode's, so a bad --duration fails here, in one line
        get_scenario(args.scenario, **({"duration": args.duration} if args.duration else {}))
    except ScenarioError as exc:
        raise SystemExit(f"comdrive sim: {exc}") from None
    if args.episodes < 1:
        raise SystemExit("comdrive sim: --episodes must be >= 1")
    return busmod.run_service(args, "sim", lambda bus: SimService(bus, args))
