"""`comdrive up`: start the stack, run a scenario, summarise, stop everything.

Each service is its own OS process (``subprocess``; nothing forks after a zenoh session is
open), connected to the launcher's listening endpoint. The launcher waits for every
liveliness token, starts the sim last, shows a one-line live status, and ends with a summary
table and JSON. A required service (the sim, the planner) that dies stops the run with its
name and exit code; an optional one (the style advisor, the viz) is reported, the time of its
loss goes into the summary, and the run goes on (the planner falls back to base weights after
its TTL). Ctrl-C stops everything. Whatever the ending, ``summary.json`` is written, atomically
and as valid JSON: complete, or partial with every finished episode and the reason
(``complete``, ``end_reason``). No process is left behind: every child runs in its own process
group, gets SIGTERM, then SIGKILL after a grace period — signalled only while its leader is
not yet reaped, so the group id cannot belong to anyone else (:mod:`services.launch.processes`);
and a launcher killed outright (SIGKILL, no chance to stop anything) takes its children along:
each child gets ``COMDRIVE_PARENT_PID`` and stops once it is re-parented
(:func:`services.common.bus.watch_parent`).
"""

from __future__ import annotations

import argparse
import collections
import logging
import math
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from services.common import bus as busmod
from services.common import jsonio
from services.common import weights as W
from services.common.runs import new_run_dir
from services.common.contract.scene import EpisodeSummary, SceneState
from services.common.contract.plan import PlanMessage
from services.common.contract.style import StyleDecision, StyleStatus
from services.launch import secure_run
from services.launch.processes import GRACE_S, Child, write_processes
from services.launch.stack import Stack, StackError, load
from services.planner.candidates import selected_kind
from services.viz.segments import INDEX_AT_CLOSE_TIMEOUT_S, segment_files
from services.common.keyexprs import PLANNER_PLAN, SIM_EPISODE, SIM_SCENE, STYLE_DECISION, STYLE_STATUS

log = logging.getLogger(__name__)

class ServiceFailed(RuntimeError):
    def __init__(self, name: str, message: str) -> None:
        super().__init__(message)
        self.name = name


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
        self.first_scene_wall: dict[int, float] = {}
        self.episode_wall: dict[int, float] = {}
        self.started_wall = time.monotonic()
        self.lost: dict[str, dict] = {}  # optional services that exited, by name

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
            return entry

    def _note_base_weights(self, plan: PlanMessage) -> None:
        """After the style service's loss: the first plan of that episode on base weights."""
        entry = self.lost.get("style")
        if entry is None or entry["base_weights_from_sim_time_s"] is not None or entry["sim_time_s"] is None:
            return
        scene = self.latest_scene
        same_episode = scene is not None and scene.seed == entry["seed"]
        if same_episode and plan.style == "" and plan.weights == W.BASE_WEIGHTS and plan.sim_time_s >= entry["sim_time_s"]:
            entry["base_weights_from_sim_time_s"] = plan.sim_time_s
            entry["base_weights_after_s"] = round(plan.sim_time_s - entry["sim_time_s"], 3)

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


def _shown_argv(argv: list[str]) -> list[str]:
    """``argv`` as logged: a backend URL's credentials masked (``backends.redact_url``)."""
    from services.style.backends import redact_url

    return [redact_url(a) if i and argv[i - 1] == "--backend" else a for i, a in enumerate(argv)]


def _service_argv(name: str, args: list[str], endpoint: str, extra_bus: list[str]) -> list[str]:
    return [sys.executable, "-m", "services.cli", name, *args, "--zenoh-connect", endpoint, *extra_bus]


def episode_report(
    scenes: list[SceneState], plans: list[PlanMessage], summary: EpisodeSummary, reference: bool
) -> dict:
    """Per-episode figures with the same keys as `comdrive eval`."""
    from services.eval import metrics as M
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
    record.styles = [p.style or None for p in plans]
    record.fallbacks = sum(selected_kind(p) == "fallback" for p in plans)
    record.escapes = sum(selected_kind(p) == "escape" for p in plans)
    ref = None
    if reference:  # the expert on the same seed, for as long as this episode ran
        from services.sim.scenarios import get_scenario

        scenario = get_scenario(summary.scenario, duration=max(round(summary.sim_time_s, 1), 1.0))
        ref = run_episode(scenario, summary.seed, "expert")
    out = summarise_episode(record, ref)
    out["deadline_misses"] = summary.deadline_misses
    out["end_reason"] = summary.reason
    # real time: how old each control and the plan it followed were, and the planner's samplers
    out["control_age_ms"] = M.percentiles(summary.control_age_ms)
    out["plan_age_s"] = M.percentiles(summary.plan_age_s)
    out["stale_plans"] = summary.stale_plans
    out["sim_overruns"] = summary.sim_overruns
    out["samplers"] = dict(collections.Counter(p.sampler for p in plans if p.sampler))
    out["degraded_plans"] = sum(p.degraded for p in plans)
    out["refused"] = dict(summary.refused)
    return out


def run(args: argparse.Namespace) -> int:
    from services.common.table import table
    from services.eval import metrics as M
    from services.eval.closed_loop import aggregate, merge_style_effects
    from services.eval.report import EVAL_COLUMNS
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
    os.umask(0o077)  # every file of the run (logs, summary, recording, keys) is the user's only
    run_dir = _claim_run_dir(args)
    endpoint = args.zenoh_listen or stack.listen
    recording = run_dir / "recording.rrd" if stack.get("viz") else None

    stop = threading.Event()
    busmod.install_signal_handlers(stop)
    secure = not (args.zenoh_config or os.environ.get(busmod.ENV_CONFIG) or args.plain_bus)
    configs: dict[str, Path] = {}
    try:
        if secure:  # per-run identities, TLS with mutual authentication, each service its own keys
            endpoint, configs = secure_run.secure_bus(run_dir / "bus", args.vehicle, [s.name for s in stack.services], endpoint)
            bus = busmod.open_session(str(configs["launcher"]), vehicle=args.vehicle)
        else:
            bus = busmod.open_session(args.zenoh_config, listen=endpoint, connect=[], vehicle=args.vehicle)
    except ImportError as exc:  # the identities need the cryptography package (a dependency)
        raise SystemExit(f"comdrive up: the authenticated bus needs the 'cryptography' package ({exc}); "
                         "install it (pip install -e .) or pass --plain-bus") from None
    except (busmod.BusError, ValueError) as exc:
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
    ages: dict[str, list[float]] = {"control_age_ms": [], "plan_age_s": []}
    try:
        # 1. everything but the sim; 2. wait for liveliness; 3. the sim
        for spec in stack.services:
            if spec.name == "sim":
                continue
            service_args, env = secure_run.secrets_to_env(spec.name, _service_args(spec.name, list(spec.args), args, recording))
            argv = _service_argv(spec.name, service_args, endpoint, extra_bus + secure_run.own_config(configs, spec.name))
            log.info("starting %s: %s", spec.name, " ".join(_shown_argv(argv[3:])))
            grace = GRACE_S + INDEX_AT_CLOSE_TIMEOUT_S if spec.name == "viz" else GRACE_S  # it indexes its file
            children.append(Child(spec.name, argv, run_dir / f"{spec.name}.log", spec.required, env, grace))
            write_processes(run_dir, children)
        names = [c.name for c in children]
        deadline = time.monotonic() + stack.ready_timeout_s
        missing = set(names)
        while missing and time.monotonic() < deadline and not stop.is_set():
            _check_children(children, collector)
            missing = bus.wait_alive([c.name for c in children if c.poll() is None], 0.2)
        if stop.is_set():
            raise KeyboardInterrupt
        if missing:
            raise ServiceFailed(sorted(missing)[0], f"service(s) {sorted(missing)} not alive after {stack.ready_timeout_s:.0f} s")
        sim_spec = stack.get("sim")
        argv = _service_argv("sim", _service_args("sim", list(sim_spec.args), args, recording), endpoint,
                             extra_bus + secure_run.own_config(configs, "sim"))
        log.info("all services alive; starting sim: %s", " ".join(_shown_argv(argv[3:])))
        children.append(Child("sim", argv, run_dir / "sim.log", True))
        write_processes(run_dir, children)

        done = 0
        last_status = 0.0
        tty = sys.stderr.isatty()
        while done < args.episodes and not stop.is_set():
            time.sleep(0.05)
            done = _collect_episodes(collector, done, args, reports, latencies, ages)
            if done >= args.episodes:
                break
            _check_children(children, collector)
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
        try:
            # an episode the sim finished just before a failure still counts
            _collect_episodes(collector, len(reports), args, reports, latencies, ages, settle_s=0.0)
        except Exception:  # noqa: BLE001 - the summary of what was finished comes first
            log.exception("could not summarise the last episode")
        for child in reversed(children):
            child.stop()
        decisions = list(collector.decisions)
        style_status = collector.style_status
        dropped = collector.dropped()
        dropped_by_key = bus.dropped()
        planner_refused = dict(collector.planner_refused)
        lost = [dict(entry) for entry in collector.lost.values()]
        bus.close()

    if failure is not None:
        end_reason = str(failure)
    elif interrupted:
        end_reason = "interrupted"
    else:
        end_reason = "completed"
    trust_report = secure_run.refusals(reports, planner_refused, dropped_by_key)
    if trust_report["tampered"]:  # a run somebody tampered with never reports a success
        for report in reports:
            report["success"] = False
    summary = aggregate(args.scenario, _planner_name(stack, args), reports, latencies)
    summary["complete"] = failure is None and not interrupted and len(reports) >= args.episodes
    summary["end_reason"] = end_reason
    summary["episodes_requested"] = args.episodes
    summary["deadline_misses"] = sum(r["deadline_misses"] for r in reports)
    summary["stale_plans"] = sum(r["stale_plans"] for r in reports)
    summary["sim_overruns"] = sum(r["sim_overruns"] for r in reports)
    summary["control_age_ms"] = M.percentiles(ages["control_age_ms"])
    summary["plan_age_s"] = M.percentiles(ages["plan_age_s"])
    summary["samplers"] = dict(sum((collections.Counter(r["samplers"]) for r in reports), collections.Counter()))
    summary["services_lost"] = lost
    summary["recording"] = str(recording) if recording else None
    segments = segment_files(recording) if recording else []
    summary["recording_segments"] = [str(p) for p in segments]
    summary["run_dir"] = str(run_dir)
    summary["bus_messages_dropped"] = dropped
    summary["bus"] = secure_run.bus_report(secure, args.vehicle, configs, configured=bool(args.zenoh_config or os.environ.get(busmod.ENV_CONFIG)))
    summary.update(trust_report)
    summary.update(style_summary(decisions))
    summary["style_effect"] = merge_style_effects(reports)
    if style_status is not None:
        summary["style_ticks"] = style_status.ticks
        summary["style_ticks_skipped"] = style_status.skipped
        summary["style_requests_abandoned"] = style_status.abandoned
    out = Path(args.summary) if args.summary else run_dir / "summary.json"
    jsonio.write_atomic(out, summary)

    if failure is not None or interrupted:
        what = "interrupted; stopped all services" if failure is None else str(failure)
        print(f"comdrive up: {what}", file=sys.stderr)
        print(f"logs: {run_dir}/", file=sys.stderr)
        print(f"partial summary ({len(reports)} of {args.episodes} episodes finished): {out}", file=sys.stderr)
        return 1 if failure is not None else 130

    print(table([summary], EVAL_COLUMNS))
    print(secure_run.trust_line(summary))
    if stack.get("style"):
        print(style_table(summary))
    for entry in lost:
        print(_lost_line(entry))
    print(f"summary: {out}")
    if recording:
        if len(segments) > 1:
            pattern = recording.with_name(f"{recording.stem}*{recording.suffix}")
            print(f"recording: {len(segments)} segments {pattern}  (open with: rerun {' '.join(map(str, segments))})")
        else:
            print(f"recording: {recording}  (open with: rerun {recording})")
    return 0


def _claim_run_dir(args: argparse.Namespace) -> Path:
    """The run's directory, 0700: ``--run-dir`` (refused when it holds an earlier run, unless
    ``--overwrite``) or a fresh ``runs/<time>[-N]/``."""
    if not args.run_dir:
        run_dir = new_run_dir(Path("runs"))  # runs/<time>[-N]/, never shared with another run
    else:
        run_dir = Path(args.run_dir)
        if run_dir.is_dir() and any(run_dir.iterdir()) and not args.overwrite:
            raise SystemExit(f"comdrive up: --run-dir {run_dir} is not empty (an earlier run?); "
                             "pass --overwrite to reuse it")
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SystemExit(f"comdrive up: cannot create --run-dir {run_dir}: {exc.strerror}") from None
    os.chmod(run_dir, 0o700)
    return run_dir


def _collect_episodes(collector: Collector, done: int, args: argparse.Namespace, reports: list[dict],
                      latencies: list[float], ages: dict[str, list[float]] | None = None,
                      settle_s: float = 0.2) -> int:
    """Summarise every episode the sim has finished since ``done``; the new count. ``ages``
    collects every step's control age and plan age (``EpisodeSummary``) for the run's figures."""
    while len(collector.episodes) > done and done < args.episodes:
        summary = collector.episodes[done]
        time.sleep(settle_s)  # let the last plan and scene arrive
        scenes, plans = collector.take_episode(summary.seed)
        report = episode_report(scenes, plans, summary, reference=not args.no_reference)
        wall = collector.episode_wall.get(summary.seed, math.nan)
        report["wall_s"] = wall
        report["steps_per_s"] = summary.steps / wall if wall and wall > 0 else math.nan
        reports.append(report)
        latencies.extend(p.cycle_latency_ms for p in plans)
        if ages is not None:
            ages["control_age_ms"].extend(summary.control_age_ms)
            ages["plan_age_s"].extend(summary.plan_age_s)
        done += 1
        log.info("episode %d/%d done: seed %d, %s", done, args.episodes, summary.seed, summary.reason)
    return done


def _lost_line(entry: dict) -> str:
    when = f"t={entry['sim_time_s']:.1f}s (seed {entry['seed']})" if entry["sim_time_s"] is not None else "before the first scene"
    line = f"lost: {entry['service']} exited with code {entry['exit_code']} at {when}"
    if entry.get("base_weights_after_s") is not None:
        line += f"; base weights from t={entry['base_weights_from_sim_time_s']:.1f}s ({entry['base_weights_after_s']:.1f} s later)"
    return line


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
    effect = summary.get("style_effect") or {}
    if effect:
        lines.append("what each style in force drove like (share of the time, mean speed, mean headway):")
        for style, fig in effect.items():
            thw = fig["time_headway_s_mean"]
            lines.append(f"  {style:<12} {100 * fig['share']:5.1f} %  {fig['mean_speed_mps']:5.2f} m/s  "
                         + ("no leader" if thw is None or thw != thw else f"{thw:4.2f} s"))
    return "\n".join(lines)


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
        override("--mode", args.mode)
    elif name == "style":
        override("--backend", args.backend)
        override("--mode", args.mode)
    elif name == "viz" and recording is not None:
        override("--save", recording)
    return out


def _check_children(children: list[Child], collector: Collector | None = None) -> None:
    """Raise :class:`ServiceFailed` for a required child that exited; report (and record in
    ``collector``) an optional one, once."""
    for child in children:
        code = child.poll()
        if code is None or child.reported:
            continue
        child.reported = True
        message = f"service {child.name!r} exited with code {code}: {child.tail(3)}"
        if child.required:
            raise ServiceFailed(child.name, message)
        if collector is not None:
            entry = collector.note_lost(child.name, code)
            if entry["sim_time_s"] is not None:
                message += f" (at sim time {entry['sim_time_s']:.1f} s)"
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
    parser.add_argument("--run-dir", default=None, help="default: runs/<time>/ (a new one)")
    parser.add_argument("--overwrite", action="store_true", help="reuse a --run-dir that is not empty")
    parser.add_argument("--no-viz", action="store_true", help="leave the viz service out")
    parser.add_argument("--no-style", action="store_true", help="leave the style service out")
    parser.add_argument("--no-reference", action="store_true",
                        help="skip the expert reference run (comfort_metric then empty)")
    parser.add_argument("--vehicle", default="ego")
    parser.add_argument("--zenoh-config", default=None, help="zenoh JSON5 config for every service")
    parser.add_argument("--zenoh-listen", default=None, help="launcher endpoint (default: the stack's)")
    parser.add_argument("--plain-bus", action="store_true",
                        help="plain TCP, no identities or access rules (default: mutual TLS with per-run "
                             "certificates and each service allowed only its own keys)")
