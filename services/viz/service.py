"""Viz service (`comdrive viz`): records the bus into a rerun recording and/or a live viewer.

Subscribes (queue hand-off, nothing else) to ``sim/scene``, ``sim/camera``, ``planner/plan``,
``style/decision`` and ``sim/episode``; publishes nothing and answers no query, so a slow
viz never slows the others: a full queue evicts its oldest message (counted, see
``Bus.dropped``) and zenoh never waits on it. Its main loop drains the queues every
:data:`POLL_S` seconds and hands each message to :class:`services.viz.recording.Recorder`.

Each plan is drawn at the ego pose of the scene it answers (same ``step``), looked up in the
last :data:`POSE_HISTORY` scenes; without that scene the newest pose is used, and without
any scene only the plan's time series are recorded.

Stops on SIGINT/SIGTERM, or after an ``EpisodeSummary`` with ``--exit-on-episode-end``;
then drains the queues once more, finalises the recording and closes the bus.
"""

from __future__ import annotations

import argparse
import collections
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from services.common import bus as busmod
from services.common import cpu
from services.common.runs import new_run_dir
from services.common.contract.scene import SceneState
from services.common.contract.plan import PlanMessage
from services.viz.recording import (
    DEFAULT_GRPC_URL, DEFAULT_SEGMENT_MB, DEFAULT_VIEWER_PORT, Pose2D, Recorder, RecorderError,
)
from services.common.keyexprs import PLANNER_PLAN, SIM_CAMERA, SIM_EPISODE, SIM_SCENE, STYLE_DECISION, Topic

log = logging.getLogger(__name__)

#: Main-loop period: how often the queues are drained (wall clock, seconds).
POLL_S = 0.05
#: The recording is flushed (and rolled over to a new segment when the current one is full,
#: see ``Recorder.maybe_rotate``) every ``Recorder.flush_every_s`` (10 s to a file, 1 s with a
#: live viewer: see ``recording.BATCH_FLUSH_S``); this for a recorder without one.
FLUSH_EVERY_S = 1.0

#: Scene poses kept to place plans (10 Hz scenes: 5 s).
POSE_HISTORY = 50

#: Queue sizes per topic: few camera frames, the one large message (docs/design/bus.md, "Payload limits").
QUEUE_SIZES = {
    "sim/scene": 256, "planner/plan": 256, "sim/camera": 8,
    "style/decision": 64, "sim/episode": 16,
}


def default_save_path(now: float | None = None) -> Path:
    """``runs/<YYYYmmdd-HHMMSS>[-N]/recording.rrd`` (relative to the working directory), in a
    run directory of its own (:func:`services.common.runs.new_run_dir`)."""
    return new_run_dir(Path("runs"), now) / "recording.rrd"


class PoseBook:
    """Recent scene poses by step, to place each plan in the world frame of its scene."""

    def __init__(self, size: int = POSE_HISTORY) -> None:
        self._poses: collections.OrderedDict[int, Pose2D] = collections.OrderedDict()
        self._size = size
        self.latest: Pose2D | None = None
        self.misses = 0  # plans placed with another step's pose

    def add(self, scene: SceneState) -> None:
        pose = Pose2D.of_scene(scene)
        if self.latest is not None and scene.step < self.latest.step:
            self._poses.clear()  # a new episode restarts the step count
        self._poses[scene.step] = pose
        self._poses.move_to_end(scene.step)
        while len(self._poses) > self._size:
            self._poses.popitem(last=False)
        self.latest = pose

    def is_ahead(self, step: int) -> bool:
        """Whether ``step`` is newer than every scene seen (its scene may be in flight)."""
        return self.latest is None or step > self.latest.step

    def pose_for(self, step: int) -> Pose2D | None:
        pose = self._poses.get(step)
        if pose is None and self.latest is not None:
            self.misses += 1
            if self.misses == 1:
                log.info("plan of step %d has no scene of that step; using step %d's pose "
                         "(further misses are only counted)", step, self.latest.step)
            return self.latest
        return pose


class VizService:
    """Wires the bus subscriptions to a :class:`Recorder`; run :meth:`run` in the main thread."""

    def __init__(
        self, bus: busmod.Bus, recorder: Recorder, *, exit_on_episode_end: bool = False,
        stop: threading.Event | None = None,
    ) -> None:
        self.bus = bus
        self.recorder = recorder
        self.exit_on_episode_end = exit_on_episode_end
        self.stop = stop if stop is not None else threading.Event()
        self.poses = PoseBook()
        self.errors: collections.Counter[str] = collections.Counter()
        self._held: list[PlanMessage] = []  # plans waiting one round for their scene

        def q(topic: Topic) -> busmod.Queue:
            return bus.queue(topic, maxsize=QUEUE_SIZES[topic.name])

        self.scenes = q(SIM_SCENE)
        self.plans = q(PLANNER_PLAN)
        self.cameras = q(SIM_CAMERA)
        self.decisions = q(STYLE_DECISION)
        self.episodes = q(SIM_EPISODE)

    def _safely(self, kind: str, fn: Callable[..., Any], *args: Any) -> None:
        """One bad message (or a rerun hiccup) is logged once per kind, never fatal."""
        try:
            fn(*args)
        except Exception:  # noqa: BLE001
            self.errors[kind] += 1
            if self.errors[kind] == 1:
                log.exception("recording a %s failed; further failures are only counted", kind)

    def drain_once(self, final: bool = False) -> int:
        """Record everything queued now; returns how many messages were handled.

        Plans are taken off their queue *before* scenes, so the scene a plan answers (sent
        first) is in this batch. A plan newer than every scene seen is held back for one
        more round (its scene may still be on its way from the sim) unless ``final``.
        """
        held, self._held = self._held, []
        plans = self.plans.drain()
        n = 0
        for scene in self.scenes.drain():
            self.poses.add(scene)
            self._safely("scene", self.recorder.log_scene, scene)
            n += 1
        for plan in held:  # held once already: place it with the best pose there is
            self._safely("plan", self.recorder.log_plan, plan, self.poses.pose_for(plan.step))
            n += 1
        for plan in plans:
            if not final and self.poses.is_ahead(plan.step):
                self._held.append(plan)
                continue
            self._safely("plan", self.recorder.log_plan, plan, self.poses.pose_for(plan.step))
            n += 1
        for frame in self.cameras.drain():
            self._safely("camera", self.recorder.log_camera, frame)
            n += 1
        for decision in self.decisions.drain():
            self._safely("decision", self.recorder.log_decision, decision)
            n += 1
        for summary in self.episodes.drain():
            self._safely("episode", self.recorder.log_episode, summary)
            log.info("episode ended: %s seed %d, %s after %d steps",
                     summary.scenario, summary.seed, summary.reason, summary.steps)
            n += 1
            if self.exit_on_episode_end:
                self.stop.set()
        return n

    def run(self) -> int:
        last_flush = time.monotonic()
        while not self.stop.is_set():
            self.drain_once()
            every_s = getattr(self.recorder, "flush_every_s", FLUSH_EVERY_S)
            if time.monotonic() - last_flush >= every_s:
                self.recorder.flush(timeout_s=max(every_s, 2.0))
                self.recorder.maybe_rotate()
                last_flush = time.monotonic()
            self.stop.wait(POLL_S)
        self.drain_once(final=True)  # whatever arrived while stopping
        log.info(
            "viz stopping: recorded %s; plans without their scene's pose: %d; "
            "recording errors: %s; dropped: %s",
            self.recorder.counts, self.poses.misses, dict(self.errors) or "none",
            self.bus.dropped() or "none",
        )
        return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("viz")
    group.add_argument("--save", metavar="FILE.rrd", default=None,
                       help="write the recording here "
                            "(default: runs/<YYYYmmdd-HHMMSS>/recording.rrd)")
    group.add_argument("--no-save", action="store_true",
                       help="write no file (only with --connect or --spawn)")
    viewer = group.add_mutually_exclusive_group()
    viewer.add_argument("--connect", metavar="URL", nargs="?", const=DEFAULT_GRPC_URL,
                        default=None, help="also stream to a running rerun viewer "
                                           f"(default URL: {DEFAULT_GRPC_URL})")
    viewer.add_argument("--spawn", action="store_true",
                        help=f"also start a rerun viewer (port {DEFAULT_VIEWER_PORT}) "
                             "and stream to it")
    group.add_argument("--segment-mb", type=float, default=DEFAULT_SEGMENT_MB,
                       help="go on in FILE.1.rrd, FILE.2.rrd, … once a file holds this much "
                            "(one recording id: `rerun FILE*.rrd` shows one recording; "
                            "0: a single file; default %(default)s)")
    group.add_argument("--index", action="store_true",
                       help="end the file with rerun's chunk index (opens faster; the viz's "
                            "memory then grows ~2.2 kB a chunk, ~1 MB a minute in lockstep, "
                            "for the whole run; default: no index, `rerun rrd optimize` adds one)")
    group.add_argument("--exit-on-episode-end", action="store_true",
                       help="stop after the sim's end-of-episode summary")
    cpu.add_arguments(parser)
    busmod.add_bus_arguments(parser)


def open_recorder(args: argparse.Namespace) -> Recorder:
    """The :class:`Recorder` the options ask for; SystemExit with one line if impossible."""
    if args.no_save and args.save:
        raise SystemExit("comdrive viz: --save and --no-save contradict each other")
    if args.no_save and not (args.connect or args.spawn):
        raise SystemExit(
            "comdrive viz: --no-save needs --connect or --spawn (nothing to record to)"
        )
    save_path = None if args.no_save else Path(args.save) if args.save else default_save_path()
    try:
        return Recorder.open(
            save_path=save_path, connect_url=args.connect, spawn=args.spawn,
            recording_name=f"comdrive {args.vehicle} {time.strftime('%Y-%m-%d %H:%M:%S')}",
            segment_mb=args.segment_mb, index=args.index,
        )
    except RecorderError as err:
        raise SystemExit(f"comdrive viz: {err}") from None


def run(args: argparse.Namespace) -> int:
    cpu.apply_from_args(args, "viz")  # before anything starts a thread (deploy/stack.toml)
    stop = threading.Event()
    busmod.install_signal_handlers(stop)  # first: a signal while starting up still stops cleanly
    recorder = open_recorder(args)
    if recorder.save_path is not None:
        log.info("recording to %s", recorder.save_path.resolve())
    if args.connect or args.spawn:
        log.info("streaming to the rerun viewer at %s",
                 args.connect or f"rerun+http://127.0.0.1:{DEFAULT_VIEWER_PORT}/proxy")
    try:
        try:
            bus = busmod.open_from_args(args)
        except busmod.BusError as err:
            log.error("%s", err)
            return 2
        try:
            service = VizService(
                bus, recorder, exit_on_episode_end=args.exit_on_episode_end, stop=stop
            )
            bus.declare_alive("viz")  # after the subscriptions: alive means listening
            return service.run()
        finally:
            started = time.monotonic()
            bus.close()
            log.info("bus closed in %.1f s", time.monotonic() - started)
    finally:
        started = time.monotonic()
        recorder.close()
        if recorder.save_path is not None:
            log.info("recording saved in %.1f s: %s", time.monotonic() - started, recorder.save_path.resolve())


if __name__ == "__main__":
    import sys

    parser = argparse.ArgumentParser(prog="comdrive viz", description=__doc__.splitlines()[0])
    add_arguments(parser)
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    sys.exit(run(parser.parse_args()))
