"""`comdrive up`: start the stack, run a scenario, summarise, stop everything.

Each service is its own OS process (``subprocess``; nothing forks after a zenoh session is
open), connected to the launcher's listening endpoint. The launcher waits for every
liveliness token, starts the sim last, shows a one-line live status, and ends with a summary
table and JSON. A required service that dies stops the run with its name and exit code;
Ctrl-C stops everything. No process is left behind: every child runs in its own process
group, gets SIGTERM, then SIGKILL after a grace period; and a launcher killed outright
(SIGKILL, no chance to stop anything) takes its children along: each child gets
``COMDRIVE_PARENT_PID`` and stops once it is re-parented (:func:`services.common.bus.watch_parent`).
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from services.common import bus as busmod
from services.common.messages import SceneState
from services.common.wire import EpisodeSummary, PlanMessage, StyleDecision, StyleStatus
from services.launch.stack import Stack, StackError, load
from services.viz.segments import segment_files

log = logging.getLogger(__name__)

GRACE_S = 5.0


class ServiceFailed(RuntimeError):
    def __init__(self, name: str, message: str) -> None:
        super().__init__(message)
        self.name = name


class Child:
    """One service process; output goes to ``<run_dir>/<name>.log``."""

    def __init__(self, name: str, argv: list[str], log_path: Path, required: bool) -> None:
        self.name = name
        self.argv = argv
        self.required = required
        self.log_path = log_path
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen(
            argv,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # own process group: signals reach its children too
            # the child stops by itself if this launcher dies without stopping it (SIGKILL)
            env={**os.environ, busmod.ENV_PARENT_PID: str(os.getpid())},
        )
        self.reported = False

    def poll(self) -> int | None:
        return self.proc.poll()

    def tail(self, lines: int = 5) -> str:
        try:
            text = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return " | ".join(text[-lines:])

    def stop(self) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(GRACE_S)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop in %.0f s: killing", self.name, GRACE_S)
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.proc.wait()
        else:  # its own children, if any, must go too
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        self._log.close()


class Collector:
    """Everything the summary needs, gathered from the bus (deduplicated by step)."""

    def __init__(self, bus: busmod.Bus) -> None:
        self.scenes: dict[tuple[int, int], SceneState] = {}  # (seed, step)
        self.plans: dict[tuple[int, int], PlanMessage] = {}
        self.decisions: list[StyleDecision] = []
        self.episodes: list[EpisodeSummary] = []
        self._lock = threading.Lock()
        self.latest_scene: SceneState | None = None
        self.latest_style = ""
        self.plan_times: collections.deque[float] = collections.deque(maxlen=50)
        self._subs = [
            bus.subscribe(bus.topic_key("sim/scene"), SceneState, self._on_scene, maxsize=4096),
            bus.subscribe(bus.topic_key("planner/plan"), PlanMessage, self._on_plan, maxsize=4096),
            bus.subscribe(bus.topic_key("style/decision"), StyleDecision, self._on_decision),
            bus.subscribe(bus.topic_key("sim/episode"), EpisodeSummary, self._on_episode),
            bus.subscribe(bus.topic_key("style/status"), StyleStatus, self._on_status),
        ]
        self.style_status: StyleStatus | None = None
        self.first_scene_wall: dict[int, float] = {}
        self.episode_wall: dict[int, float] = {}

    def _on_scene(self, scene: SceneState) -> None:
        with self._lock:
            self.first_scene_wall.setdefault(scene.seed, time.monotonic())
            self.scenes.setdefault((scene.seed, scene.step), scene)
            self.latest_scene = scene

    def _on_plan(self, plan: PlanMessage) -> None:
        with self._lock:
            seed = self.latest_scene.seed if self.latest_scene is not None else -1
            self.plans.setdefault((seed, plan.step), plan)
            self.plan_times.append(time.monotonic())
            self.latest_style = plan.style

    def _on_decision(self, decision: StyleDecision) -> None:
        with self._lock:
            self.decisions.append(decision)

    def _on_status(self, status: StyleStatus) -> None:
        with self._lock:
            self.style_status = status

    def _on_episode(self, summary: EpisodeSummary) -> None:
        with self._lock:
            self.episode_wall[summary.seed] = time.monotonic() - self.first_scene_wall.get(summary.seed, time.monotonic())
            self.episodes.append(summary)

    def take_episode(self, seed: int) -> tuple[list[SceneState], list[PlanMessage]]:
        """The scenes and plans of the episode of ``seed`` (removed from the collector)."""
        with self._lock:
            scenes = [self.scenes.pop(k) for k in sorted(k for k in self.scenes if k[0] == seed)]
            plans = [self.plans.pop(k) for k in sorted(k for k in self.plans if k[0] == seed)]
        return scenes, plans

    def planner_hz(self) -> float:
        with self._lock:
            times = list(self.plan_times)
        if len(times) < 2 or time.monotonic() - times[-1] > 2.0:
            return 0.0
        return (len(times) - 1) / max(times[-1] - times[0], 1e-6)

    def dropped(self) -> int:
        return sum(sum(s.dropped.values()) for s in self._subs)


def status_line(collector: Collector) -> str:
    scene = collector.latest_scene
    if scene is None:
        return "waiting for the first scene…"
    return (
        f"t={scene.sim_time_s:6.1f}s  v={scene.ego.speed_mps:5.1f} m/s  lane={scene.lane_index}"
        f"/{scene.lane_count}  style={collector.latest_style or 'base'}  "
        f"planner={collector.planner_hz():5.1f} Hz  decisions={len(collector.decisions)}"
    )


def _service_argv(name: str, args: list[str], endpoint: str, extra_bus: list[str]) -> list[str]:
    return [sys.executable, "-m", "services.cli", name, *args, "--zenoh-connect", endpoint, *extra_bus]


def episode_report(
    scenes: list[SceneState], plans: list[PlanMessage], summary: EpisodeSummary, reference: bool
) -> dict:
    """Per-episode figures with the same keys as `comdrive eval`."""
    from services.eval.closed_loop import EpisodeRecord, run_episode, summarise_episode

    record = EpisodeRecord(
        scenario=summary.scenario, seed=summary.seed, planner=plans[0].planner if plans else "?",
        dt_s=scenes[1].sim_time_s - scenes[0].sim_time_s if len(scenes) > 1 else 0.1,
    )
    for scene in scenes:
        record.add_scene(scene)
    record.steps = summary.steps
    record.plans = [np.asarray(p.candidates[p.selected], dtype=float) for p in plans]
    record.latencies_ms = [p.cycle_latency_ms for p in plans]
    record.fallbacks = sum(p.fallback for p in plans)
    record.escapes = sum(p.escape for p in plans)
    ref = None
    if reference:  # the expert on the same seed, for as long as this episode ran
        from services.sim.scenarios import get_scenario

        scenario = get_scenario(summary.scenario, duration=max(round(summary.sim_time_s, 1), 1.0))
        ref = run_episode(scenario, summary.seed, "expert")
    out = summarise_episode(record, ref)
    out["deadline_misses"] = summary.deadline_misses
    out["end_reason"] = summary.reason
    return out


def run(args: argparse.Namespace) -> int:
    from services.eval.closed_loop import aggregate
    from services.eval.report import table
    from services.sim.scenarios import ScenarioError, get_scenario

    try:
        get_scenario(args.scenario)
        stack = load(args.stack)
    except (ScenarioError, StackError) as exc:
        raise SystemExit(f"comdrive up: {exc}") from None
    if args.no_viz:
        stack = stack.without("viz")
    if args.no_style:
        stack = stack.without("style")
    run_dir = Path(args.run_dir or Path("runs") / time.strftime("%Y%m%d-%H%M%S"))
    run_dir.mkdir(parents=True, exist_ok=True)
    endpoint = args.zenoh_listen or stack.listen
    recording = run_dir / "recording.rrd" if stack.get("viz") else None

    stop = threading.Event()
    busmod.install_signal_handlers(stop)
    try:
        bus = busmod.open_session(args.zenoh_config, listen=endpoint, connect=[], vehicle=args.vehicle)
    except busmod.BusError as exc:
        raise SystemExit(f"comdrive up: {exc}") from None
    extra_bus = ["--vehicle", args.vehicle]
    if args.zenoh_config:
        extra_bus += ["--zenoh-config", args.zenoh_config]
    collector = Collector(bus)
    children: list[Child] = []
    failure: ServiceFailed | None = None
    interrupted = False
    reports: list[dict] = []
    latencies: list[float] = []
    try:
        # 1. everything but the sim; 2. wait for liveliness; 3. the sim
        for spec in stack.services:
            if spec.name == "sim":
                continue
            argv = _service_argv(spec.name, _service_args(spec.name, list(spec.args), args, recording), endpoint, extra_bus)
            log.info("starting %s: %s", spec.name, " ".join(argv[3:]))
            children.append(Child(spec.name, argv, run_dir / f"{spec.name}.log", spec.required))
        names = [c.name for c in children]
        deadline = time.monotonic() + stack.ready_timeout_s
        missing = set(names)
        while missing and time.monotonic() < deadline and not stop.is_set():
            _check_children(children, stop_on_optional=True)
            missing = bus.wait_alive(names, 0.2)
        if stop.is_set():
            raise KeyboardInterrupt
        if missing:
            raise ServiceFailed(sorted(missing)[0], f"service(s) {sorted(missing)} not alive after {stack.ready_timeout_s:.0f} s")
        sim_spec = stack.get("sim")
        argv = _service_argv("sim", _service_args("sim", list(sim_spec.args), args, recording), endpoint, extra_bus)
        log.info("all services alive; starting sim: %s", " ".join(argv[3:]))
        children.append(Child("sim", argv, run_dir / "sim.log", True))

        done = 0
        last_status = 0.0
        tty = sys.stderr.isatty()
        while done < args.episodes and not stop.is_set():
            time.sleep(0.05)
            _check_children(children)
            while len(collector.episodes) > done:
                summary = collector.episodes[done]
                time.sleep(0.2)  # let the last plan and scene arrive
                scenes, plans = collector.take_episode(summary.seed)
                report = episode_report(scenes, plans, summary, reference=not args.no_reference)
                wall = collector.episode_wall.get(summary.seed, float("nan"))
                report["wall_s"] = wall
                report["steps_per_s"] = summary.steps / wall if wall and wall > 0 else float("nan")
                reports.append(report)
                latencies.extend(p.cycle_latency_ms for p in plans)
                done += 1
                log.info("episode %d/%d done: seed %d, %s", done, args.episodes, summary.seed, summary.reason)
            now = time.monotonic()
            if now - last_status > (0.5 if tty else 5.0):
                line = status_line(collector)
                if tty:
                    sys.stderr.write("\r\033[K" + line)
                    sys.stderr.flush()
                else:
                    log.info(line)
                last_status = now
        if tty:
            sys.stderr.write("\n")
        if stop.is_set() and done < args.episodes:
            interrupted = True
    except ServiceFailed as exc:
        failure = exc
    except KeyboardInterrupt:
        interrupted = True
    finally:
        for child in reversed(children):
            child.stop()
        decisions = list(collector.decisions)
        style_status = collector.style_status
        dropped = collector.dropped()
        bus.close()

    if failure is not None:
        print(f"comdrive up: {failure}", file=sys.stderr)
        print(f"logs: {run_dir}/", file=sys.stderr)
        return 1
    if interrupted:
        print(f"comdrive up: interrupted; stopped all services (logs: {run_dir}/)", file=sys.stderr)
        return 130

    summary = aggregate(args.scenario, _planner_name(stack, args), reports, latencies)
    summary["deadline_misses"] = sum(r["deadline_misses"] for r in reports)
    summary["recording"] = str(recording) if recording else None
    segments = segment_files(recording) if recording else []
    summary["recording_segments"] = [str(p) for p in segments]
    summary["run_dir"] = str(run_dir)
    summary["bus_messages_dropped"] = dropped
    summary.update(style_summary(decisions))
    if style_status is not None:
        summary["style_ticks"] = style_status.ticks
        summary["style_ticks_skipped"] = style_status.skipped
        summary["style_requests_abandoned"] = style_status.abandoned
    print(table([summary]))
    if stack.get("style"):
        print(style_table(summary))
    out = Path(args.summary) if args.summary else run_dir / "summary.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=2, default=_json_default))
    print(f"summary: {out}")
    if recording:
        if len(segments) > 1:
            pattern = recording.with_name(f"{recording.stem}*{recording.suffix}")
            print(f"recording: {len(segments)} segments {pattern}  (open with: rerun {' '.join(map(str, segments))})")
        else:
            print(f"recording: {recording}  (open with: rerun {recording})")
    return 0


def style_summary(decisions: list[StyleDecision]) -> dict:
    rejections = collections.Counter(d.rejection_reason.split(":")[0] for d in decisions if not d.accepted)
    styles = collections.Counter(d.style for d in decisions if d.accepted)
    return {
        "style_decisions": [
            {
                "sim_time_s": d.sim_time_s,
                "style": d.style,
                "accepted": d.accepted,
                "adjustments": [{"weight": a.weight, "level": a.level, "factor": a.factor} for a in d.adjustments],
                "rejection_reason": d.rejection_reason,
                "latency_s": d.latency_s,
            }
            for d in decisions
        ],
        "style_accepted": sum(d.accepted for d in decisions),
        "style_styles": dict(styles),
        "style_rejections": dict(rejections),
    }


def style_table(summary: dict) -> str:
    lines = ["style decisions:"]
    for d in summary["style_decisions"]:
        adj = ", ".join(f"{a['weight']}×{a['factor']:g}({a['level']})" for a in d["adjustments"])
        verdict = d["style"] + (f"  [{adj}]" if adj else "") if d["accepted"] else f"REJECTED: {d['rejection_reason']}"
        lines.append(f"  t={d['sim_time_s']:5.1f}s  {verdict}")
    if "style_ticks_skipped" in summary:
        lines.append(f"  ticks skipped (request in flight): {summary['style_ticks_skipped']}")
    return "\n".join(lines)


def _json_default(value):
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value)}")


def _planner_name(stack: Stack, args: argparse.Namespace) -> str:
    if args.planner:
        return args.planner
    spec = stack.get("planner")
    if spec and "--planner" in spec.args:
        return spec.args[spec.args.index("--planner") + 1]
    return "fts"


def _service_args(name: str, base: list[str], args: argparse.Namespace, recording: Path | None) -> list[str]:
    """The stack's arguments plus what `comdrive up`'s own options say for that service."""
    out = list(base)

    def override(flag: str, value) -> None:
        if value is None:
            return
        if flag in out:
            i = out.index(flag)
            del out[i : i + 2]
        out.extend([flag, str(value)])

    if name == "sim":
        override("--scenario", args.scenario)
        override("--seed", args.seed)
        override("--episodes", args.episodes)
        override("--duration", args.duration)
        override("--mode", args.mode)
    elif name == "planner":
        override("--planner", args.planner)
    elif name == "style":
        override("--backend", args.backend)
        override("--mode", args.mode)
    elif name == "viz" and recording is not None:
        override("--save", recording)
    return out


def _check_children(children: list[Child], stop_on_optional: bool = False) -> None:
    for child in children:
        code = child.poll()
        if code is None or child.reported:
            continue
        child.reported = True
        message = f"service {child.name!r} exited with code {code}: {child.tail(3)}"
        if child.required:
            raise ServiceFailed(child.name, message)
        log.warning("%s (optional: the run goes on)", message)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--stack", default=None, help="stack file (default: deploy/stack.toml)")
    parser.add_argument("--scenario", default="highway-4-2.0")
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--duration", type=float, default=None, help="sim seconds per episode")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default=None)
    parser.add_argument("--planner", default=None, help="override the stack's planner")
    parser.add_argument("--backend", default=None, help="style backend URL (default: the stack's, mock://)")
    parser.add_argument("--summary", default=None, help="summary JSON (default: RUN_DIR/summary.json)")
    parser.add_argument("--run-dir", default=None, help="default: runs/<time>/")
    parser.add_argument("--no-viz", action="store_true", help="leave the viz service out")
    parser.add_argument("--no-style", action="store_true", help="leave the style service out")
    parser.add_argument("--no-reference", action="store_true",
                        help="skip the expert reference run (comfort_metric then empty)")
    parser.add_argument("--vehicle", default="ego")
    parser.add_argument("--zenoh-config", default=None, help="zenoh JSON5 config for every service")
    parser.add_argument("--zenoh-listen", default=None, help="launcher endpoint (default: the stack's)")
