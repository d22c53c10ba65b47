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
import dataclasses
import logging
import math
import os
import socket
import sys
import threading
import time
from pathlib import Path

from services.common import bus as busmod
from services.common import jsonio
from services.common.runs import new_run_dir
from services.launch import secure_run
from services.launch.collector import Collector, status_line
from services.launch.processes import GRACE_S, Child, write_processes
from services.launch.stack import Stack, StackError, load
from services.launch.summary import Outcome, episode_report, print_summary, summarise
from services.viz.segments import INDEX_AT_CLOSE_TIMEOUT_S

log = logging.getLogger(__name__)


class ServiceFailed(RuntimeError):
    def __init__(self, name: str, message: str) -> None:
        super().__init__(message)
        self.name = name


@dataclasses.dataclass(frozen=True)
class UpOptions:
    """The options of `comdrive up` (:func:`add_arguments`), typed; None: the stack's own."""

    stack: str | None = None
    scenario: str = "highway-4-2.0"
    seed: int = 1000
    episodes: int = 1
    duration: float | None = None  # sim s per episode
    mode: str | None = None  # lockstep | realtime
    planner: str | None = None
    backend: str | None = None
    preference: str | None = None  # the passenger's, into the style prompt
    switch_after: int | None = None  # answers in a row before the style switches
    min_dwell_s: float | None = None  # sim s a style stays in force before it may be left
    summary: str | None = None  # default RUN_DIR/summary.json
    run_dir: str | None = None  # default runs/<time>/
    overwrite: bool = False
    no_viz: bool = False
    no_style: bool = False
    no_reference: bool = False
    vehicle: str = "ego"
    zenoh_config: str | None = None
    zenoh_listen: str | None = None
    plain_bus: bool = False

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> UpOptions:
        given = vars(args)
        return cls(**{f.name: given[f.name] for f in dataclasses.fields(cls)})


@dataclasses.dataclass
class Launch:
    """A run under way: its stack, directory and bus, and the processes started so far."""

    stack: Stack
    run_dir: Path
    recording: Path | None  # the viz's file, None without a viz
    bus: busmod.Bus
    endpoint: str  # where the services connect
    extra_bus: list[str]  # the bus options every service gets
    configs: dict[str, Path]  # each party's zenoh config (the authenticated bus)
    secure: bool
    stop: threading.Event
    collector: Collector
    children: list[Child] = dataclasses.field(default_factory=list)


def run(args: argparse.Namespace) -> int:
    """`comdrive up`: start the stack, supervise it until the episodes are done (or a required
    service fails, or Ctrl-C), stop everything, then summarise and print."""
    options = UpOptions.from_args(args)
    launch = open_run(options)
    outcome = Outcome()
    try:
        start(launch, options)
        supervise(launch, options, outcome)
    except ServiceFailed as exc:
        outcome.failure = str(exc)
    except KeyboardInterrupt:
        outcome.interrupted = True
    finally:
        finish(launch, options, outcome)
    configured = bool(options.zenoh_config or os.environ.get(busmod.ENV_CONFIG))
    bus_report = secure_run.bus_report(launch.secure, options.vehicle, launch.configs, configured=configured)
    summary = summarise(outcome, options.scenario, _planner_name(launch.stack, options), options.episodes,
                        launch.recording, launch.run_dir, bus_report)
    out = Path(options.summary) if options.summary else launch.run_dir / "summary.json"
    jsonio.write_atomic(out, summary)
    return print_summary(summary, outcome, out, with_style=launch.stack.get("style") is not None)


def open_run(options: UpOptions) -> Launch:
    """Check the scenario and the stack, claim the run's directory and open the launcher's bus
    (authenticated unless a zenoh config or ``--plain-bus`` says otherwise); nothing started yet."""
    from services.sim.scenarios import ScenarioError, get_scenario

    from services.common.contract.style import check_preference_text
    from services.style.stream import steadiness

    try:
        get_scenario(options.scenario)
        stack = load(options.stack)
        if options.preference is not None:
            check_preference_text(options.preference)
        steadiness(options.switch_after, options.min_dwell_s)
    except (ScenarioError, StackError, ValueError) as exc:
        raise SystemExit(f"comdrive up: {exc}") from None
    if options.no_viz:
        stack = stack.without("viz")
    if options.no_style:
        stack = stack.without("style")
    os.umask(0o077)  # every file of the run (logs, summary, recording, keys) is the user's only
    run_dir = _claim_run_dir(options)
    endpoint = options.zenoh_listen or free_if_taken(stack.listen)
    recording = run_dir / "recording.rrd" if stack.get("viz") else None
    stop = threading.Event()
    busmod.install_signal_handlers(stop)
    secure = not (options.zenoh_config or os.environ.get(busmod.ENV_CONFIG) or options.plain_bus)
    configs: dict[str, Path] = {}
    try:
        if secure:  # per-run identities, TLS with mutual authentication, each service its own keys
            endpoint, configs = secure_run.secure_bus(run_dir / "bus", options.vehicle,
                                                      [s.name for s in stack.services], endpoint)
            bus = busmod.open_session(str(configs["launcher"]), vehicle=options.vehicle)
        else:
            bus = busmod.open_session(options.zenoh_config, listen=endpoint, connect=[], vehicle=options.vehicle)
    except ImportError as exc:  # the identities need the cryptography package (a dependency)
        raise SystemExit(f"comdrive up: the authenticated bus needs the 'cryptography' package ({exc}); "
                         "install it (pip install -e .) or pass --plain-bus") from None
    except (busmod.BusError, ValueError) as exc:
        raise SystemExit(f"comdrive up: {exc}") from None
    extra_bus = ["--vehicle", options.vehicle]
    if options.zenoh_config:
        extra_bus += ["--zenoh-config", options.zenoh_config]
    return Launch(stack, run_dir, recording, bus, endpoint, extra_bus, configs, secure, stop, Collector(bus))


def free_if_taken(endpoint: str) -> str:
    """``endpoint``, or the same host on a free port where that port is taken (another stack
    on this machine): the stack's default is a default, not a requirement; an endpoint given
    with ``--zenoh-listen`` is kept as it is. Endpoints that are not ``proto/host:port`` are kept."""
    proto, sep, address = endpoint.partition("/")
    host, colon, port = address.rpartition(":")
    if not (sep and colon and port.isdigit()):
        return endpoint
    host = host.strip("[]")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((host, int(port)))
            return endpoint
        except OSError:
            pass
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.bind((host, 0))
        free = probe.getsockname()[1]
    shown_host = f"[{host}]" if family == socket.AF_INET6 else host
    chosen = f"{proto}/{shown_host}:{free}"
    log.warning("%s is taken (another stack on this machine?): this run listens on %s", endpoint, chosen)
    return chosen


def start(launch: Launch, options: UpOptions) -> None:
    """Start every service but the sim, wait for their liveliness tokens, then start the sim.
    Raises :class:`ServiceFailed` for a required service that exits or never comes alive."""
    for spec in launch.stack.services:
        if spec.name == "sim":
            continue
        service_args, env = secure_run.secrets_to_env(
            spec.name, _service_args(spec.name, list(spec.args), options, launch.recording))
        argv = _service_argv(spec.name, service_args, launch.endpoint,
                             launch.extra_bus + secure_run.own_config(launch.configs, spec.name))
        log.info("starting %s: %s", spec.name, " ".join(_shown_argv(argv[3:])))
        grace = GRACE_S + INDEX_AT_CLOSE_TIMEOUT_S if spec.name == "viz" else GRACE_S  # it indexes its file
        launch.children.append(Child(spec.name, argv, launch.run_dir / f"{spec.name}.log", spec.required, env, grace))
        write_processes(launch.run_dir, launch.children)
    timeout_s = launch.stack.ready_timeout_s
    deadline = time.monotonic() + timeout_s
    missing = {c.name for c in launch.children}
    while missing and time.monotonic() < deadline and not launch.stop.is_set():
        _check_children(launch.children, launch.collector)
        missing = launch.bus.wait_alive([c.name for c in launch.children if c.poll() is None], 0.2)
    if launch.stop.is_set():
        raise KeyboardInterrupt
    if missing:
        raise ServiceFailed(sorted(missing)[0], f"service(s) {sorted(missing)} not alive after {timeout_s:.0f} s")
    sim_spec = launch.stack.get("sim")
    argv = _service_argv("sim", _service_args("sim", list(sim_spec.args), options, launch.recording), launch.endpoint,
                         launch.extra_bus + secure_run.own_config(launch.configs, "sim"))
    log.info("all services alive; starting sim: %s", " ".join(_shown_argv(argv[3:])))
    launch.children.append(Child("sim", argv, launch.run_dir / "sim.log", True))
    write_processes(launch.run_dir, launch.children)


def supervise(launch: Launch, options: UpOptions, outcome: Outcome) -> None:
    """Summarise each episode as the sim finishes it and show the live status line (stderr)
    until ``options.episodes`` are done or a stop is asked for; a required service that exits
    raises :class:`ServiceFailed`."""
    done = 0
    last_status = 0.0
    tty = sys.stderr.isatty()
    while done < options.episodes and not launch.stop.is_set():
        time.sleep(0.05)
        done = _collect_episodes(launch.collector, done, options, outcome)
        if done >= options.episodes:
            break
        _check_children(launch.children, launch.collector)
        now = time.monotonic()
        if now - last_status > (0.5 if tty else 5.0):
            line = status_line(launch.collector)
            if tty:
                sys.stderr.write("\r\033[K" + line)
                sys.stderr.flush()
            else:
                log.info(line)
            last_status = now
    if tty:
        sys.stderr.write("\n")
    if launch.stop.is_set() and done < options.episodes:
        outcome.interrupted = True


def finish(launch: Launch, options: UpOptions, outcome: Outcome) -> None:
    """Whatever the ending: count an episode the sim finished just before it, stop every
    child, keep what the bus gathered (``outcome``) and close the bus."""
    try:
        _collect_episodes(launch.collector, len(outcome.reports), options, outcome, settle_s=0.0)
    except Exception:  # noqa: BLE001 - the summary of what was finished comes first
        log.exception("could not summarise the last episode")
    for child in reversed(launch.children):
        child.stop()
    collector = launch.collector
    outcome.decisions = list(collector.decisions)
    outcome.style_status = collector.style_status
    outcome.dropped = collector.dropped()
    outcome.dropped_by_key = launch.bus.dropped()
    outcome.planner_refused = dict(collector.planner_refused)
    outcome.lost = [dict(entry) for entry in collector.lost.values()]
    launch.bus.close()


def _shown_argv(argv: list[str]) -> list[str]:
    """``argv`` as logged: a backend URL's credentials masked (``backends.redact_url``)."""
    from services.style.backends import redact_url

    return [redact_url(a) if i and argv[i - 1] == "--backend" else a for i, a in enumerate(argv)]


def _service_argv(name: str, args: list[str], endpoint: str, extra_bus: list[str]) -> list[str]:
    return [sys.executable, "-m", "services.cli", name, *args, "--zenoh-connect", endpoint, *extra_bus]


def _claim_run_dir(options: UpOptions) -> Path:
    """The run's directory, 0700: ``--run-dir`` (refused when it holds an earlier run, unless
    ``--overwrite``) or a fresh ``runs/<time>[-N]/``."""
    if not options.run_dir:
        run_dir = new_run_dir(Path("runs"))  # runs/<time>[-N]/, never shared with another run
    else:
        run_dir = Path(options.run_dir)
        if run_dir.is_dir() and any(run_dir.iterdir()) and not options.overwrite:
            raise SystemExit(f"comdrive up: --run-dir {run_dir} is not empty (an earlier run?); "
                             "pass --overwrite to reuse it")
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SystemExit(f"comdrive up: cannot create --run-dir {run_dir}: {exc.strerror}") from None
    os.chmod(run_dir, 0o700)
    return run_dir


def _collect_episodes(collector: Collector, done: int, options: UpOptions, outcome: Outcome,
                      settle_s: float = 0.2) -> int:
    """Summarise every episode the sim has finished since ``done`` into ``outcome`` (its report,
    its plans' latencies, every step's control age and plan age); the new count."""
    while len(collector.episodes) > done and done < options.episodes:
        summary = collector.episodes[done]
        time.sleep(settle_s)  # let the last plan and scene arrive
        scenes, plans, wall = collector.take_episode(done)
        if scenes and scenes[0].seed != summary.seed:
            log.warning("episode %d: its scenes are of seed %d, its summary of seed %d",
                        done + 1, scenes[0].seed, summary.seed)
        report = episode_report(scenes, plans, summary, reference=not options.no_reference)
        report["wall_s"] = wall
        report["steps_per_s"] = summary.steps / wall if wall and wall > 0 else math.nan
        outcome.reports.append(report)
        outcome.latencies.extend(p.cycle_latency_ms for p in plans)
        outcome.ages["control_age_ms"].extend(summary.control_age_ms)
        outcome.ages["plan_age_s"].extend(summary.plan_age_s)
        done += 1
        log.info("episode %d/%d done: seed %d, %s", done, options.episodes, summary.seed, summary.reason)
    return done


def _planner_name(stack: Stack, options: UpOptions) -> str:
    if options.planner:
        return options.planner
    spec = stack.get("planner")
    if spec and "--planner" in spec.args:
        return spec.args[spec.args.index("--planner") + 1]
    return "fts"


def _service_args(name: str, base: list[str], options: UpOptions, recording: Path | None) -> list[str]:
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
        override("--scenario", options.scenario)
        override("--seed", options.seed)
        override("--episodes", options.episodes)
        override("--duration", options.duration)
        override("--mode", options.mode)
    elif name == "planner":
        override("--planner", options.planner)
        override("--mode", options.mode)
    elif name == "style":
        override("--backend", options.backend)
        override("--mode", options.mode)
        override("--preference", options.preference)
        override("--switch-after", options.switch_after)
        override("--min-dwell-s", options.min_dwell_s)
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
    parser.add_argument("--preference", default=None,
                        help='the passenger\'s preference, e.g. "relaxed" or "in a hurry" (into the style prompt; '
                             "`comdrive prefer` changes it while the stack runs)")
    parser.add_argument("--switch-after", type=int, default=None,
                        help="style answers in a row that must call for the aggressive style before it is taken "
                             "(a switch to conservative waits for no second answer)")
    parser.add_argument("--min-dwell-s", type=float, default=None,
                        help="sim seconds a style stays in force before an answer may leave it, unless it calls "
                             "for caution urgently (default: the style service's, 15; 0: no dwell)")
    parser.add_argument("--summary", default=None, help="summary JSON (default: RUN_DIR/summary.json)")
    parser.add_argument("--run-dir", default=None, help="default: runs/<time>/ (a new one)")
    parser.add_argument("--overwrite", action="store_true", help="reuse a --run-dir that is not empty")
    parser.add_argument("--no-viz", action="store_true", help="leave the viz service out")
    parser.add_argument("--no-style", action="store_true", help="leave the style service out")
    parser.add_argument("--no-reference", action="store_true",
                        help="skip the expert reference run (comfort_metric then empty)")
    parser.add_argument("--vehicle", default="ego")
    parser.add_argument("--zenoh-config", default=None, help="zenoh JSON5 config for every service")
    parser.add_argument("--zenoh-listen", default=None,
                        help="launcher endpoint (default: the stack's, or a free port beside it where that one is taken)")
    parser.add_argument("--plain-bus", action="store_true",
                        help="plain TCP, no identities or access rules (default: mutual TLS with per-run "
                             "certificates and each service allowed only its own keys)")
