"""Style service (`comdrive style --backend URL`): the VLM-guided weight adjuster on the bus.

Every ``--period-s`` (sim time in lockstep, wall time in real-time mode) it takes the newest
camera frame (asking the sim's ``sim/camera_latest`` queryable when it has none) and the
newest scene, renders the prompt with k few-shot examples, and asks the backend in a worker
thread. It publishes every answer on ``style/decision`` (accepted or rejected, with the
reason), each accepted one as a reset-then-adjust ``style/weights`` update, and its counters
on ``style/status``. It never blocks the planner: the planner only ever sees updates.
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time

from services.common import bus as busmod
from services.common import cpu
from services.common.contract.scene import EpisodeTracker, SceneState
from services.common.contract.camera import CameraFrame
from services.style.backends import make_backend
from services.style.fewshot import FewShotError
from services.style.prompting import PromptBuilder, PromptTemplateError
from services.style.stream import (
    DEFAULT_PERIOD_S,
    DEFAULT_SHOTS,
    DEFAULT_MIN_DWELL_S,
    DEFAULT_SWITCH_AFTER,
    DEFAULT_TIMEOUT_S,
    StyleStream,
    load_default_examples,
)
from services.common.contract.style import Preference
from services.common.keyexprs import (
    PASSENGER_PREFERENCE, SIM_CAMERA, SIM_CAMERA_LATEST, SIM_SCENE, STYLE_DECISION, STYLE_STATUS, STYLE_WEIGHTS,
)

log = logging.getLogger(__name__)


class StyleService:
    def __init__(self, bus: busmod.Bus, stream: StyleStream, mode: str) -> None:
        self.bus = bus
        self.stream = stream
        self.mode = mode
        self.scenes = bus.latest(SIM_SCENE)
        self.frames = bus.latest(SIM_CAMERA)
        self.decision_pub = bus.publisher(STYLE_DECISION)
        self.weights_pub = bus.publisher(STYLE_WEIGHTS)
        self.status_pub = bus.publisher(STYLE_STATUS)
        self.stop = threading.Event()
        self._frame: CameraFrame | None = None
        self._scene: SceneState | None = None
        self.episodes = EpisodeTracker()
        self._wall0 = time.monotonic()
        self._preference_seq = -1
        self.preferences = bus.subscribe(PASSENGER_PREFERENCE, self.on_preference)

    def on_preference(self, message: Preference) -> None:
        """The passenger's new preference (checked on decoding), from the next request on; a
        replayed or older ``seq`` is ignored."""
        if message.seq <= self._preference_seq:
            log.warning("preference %d ignored: not after %d", message.seq, self._preference_seq)
            return
        self._preference_seq = message.seq
        self.stream.set_preference(message.text)
        self.status_pub.put(self.stream.status(self._now_s()))  # what `comdrive prefer` waits for

    def _now_s(self) -> float:
        if self.mode == "realtime":
            return time.monotonic() - self._wall0
        return self._scene.sim_time_s if self._scene is not None else 0.0

    def _camera(self) -> bytes | None:
        frame = self.frames.get()
        if frame is not None:
            self._frame = frame
        if self._frame is None:
            self._frame = self.bus.query(SIM_CAMERA_LATEST, timeout_s=1.0)
        return self._frame.jpeg if self._frame is not None else None

    def on_scene(self, scene: SceneState) -> None:
        """Take ``scene`` as the newest; a new episode ticks again at its start, with a new frame."""
        if self.episodes.is_new(scene):
            self.stream.reset_clock()
            self._frame = None
        self._scene = scene

    def run(self) -> int:
        while not self.stop.is_set():
            scene = self.scenes.wait(timeout_s=0.05)
            if scene is not None:
                self.on_scene(scene)
            result = self.stream.poll()
            if result is not None:
                decision, update = result
                self.decision_pub.put(decision)
                if update is not None:
                    self.weights_pub.put(update)
                self.status_pub.put(self.stream.status(self._now_s()))
            if self._scene is None:
                continue
            now = self._now_s()
            if self.stream.due(now):
                self.stream.tick(now, self._scene, self._camera())
                self.status_pub.put(self.stream.status(now))
        log.info(
            "style stopping: %d ticks, %d requests, %d skipped, %d abandoned, %d accepted, rejections %s",
            self.stream.ticks, self.stream.requests, self.stream.skipped, self.stream.abandoned,
            self.stream.accepted, dict(self.stream.rejections),
        )
        return 0


#: The backend URL from the environment: how `comdrive up` hands it over, so that it never
#: shows on a command line (``/proc/<pid>/cmdline`` is readable by every local user).
ENV_BACKEND = "COMDRIVE_STYLE_BACKEND"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", default=None,
                        help="mock://[?faults] | ollama://HOST:PORT/MODEL | openai+http://HOST:PORT/v1?model=NAME "
                             f"(default: ${ENV_BACKEND}, else mock://)")
    parser.add_argument("--period-s", type=float, default=DEFAULT_PERIOD_S)
    parser.add_argument("--timeout-s", type=float, default=DEFAULT_TIMEOUT_S, help="abandon a request after this")
    parser.add_argument("--shots", type=int, default=DEFAULT_SHOTS, help="few-shot examples per prompt")
    parser.add_argument("--switch-after", type=int, default=DEFAULT_SWITCH_AFTER,
                        help="answers in a row that must call for the aggressive style before switching to it; "
                             "a switch to conservative waits for no second answer (1 with --min-dwell-s 0: every answer taken)")
    parser.add_argument("--min-dwell-s", type=float, default=DEFAULT_MIN_DWELL_S,
                        help="seconds a style stays in force before an answer may switch away from it, "
                             "unless it calls for caution urgently (0: no dwell)")
    parser.add_argument("--preference", default=None,
                        help='the passenger\'s preference, e.g. "relaxed" or "in a hurry" (a prompt variable; '
                             "`comdrive prefer` changes it while the stack runs)")
    parser.add_argument("--examples", default=None, help="few-shot example dir (default: fewshot_dataset/curated)")
    parser.add_argument("--templates", default=None, help="prompt template dir (default: prompts/)")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                        help="lockstep: the period is sim time; realtime: wall time")
    cpu.add_arguments(parser)
    busmod.add_bus_arguments(parser)


def run(args: argparse.Namespace) -> int:
    cpu.apply_from_args(args, "style")  # before anything starts a thread (deploy/stack.toml)
    if args.backend is None:
        args.backend = os.environ.get(ENV_BACKEND) or "mock://"
    try:
        backend = make_backend(args.backend)
        examples = load_default_examples(args.examples)
        templates = PromptBuilder(args.templates)
        stream = StyleStream(
            backend, args.backend, period_s=args.period_s, timeout_s=args.timeout_s,
            shots=args.shots, examples=examples, templates=templates, switch_after=args.switch_after,
            min_dwell_s=args.min_dwell_s,
        )
        if args.preference is not None:
            stream.set_preference(args.preference)
    except (ValueError, FewShotError, PromptTemplateError) as exc:
        raise SystemExit(f"comdrive style: {exc}") from None
    try:
        return busmod.run_service(args, "style", lambda bus: StyleService(bus, stream, args.mode))
    finally:
        backend.close()
