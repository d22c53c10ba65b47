"""Key expressions of ComDrive: the one place where zenoh keys are built and documented.

Key space (docs/design/bus.md, "Key space")::

    comdrive/@v1/<vehicle>/<service>/<topic>      data topics and queryables
    comdrive/@v1/<vehicle>/alive/<service>        liveliness token of a running service

``@v1`` is a *verbatim* chunk: zenoh wildcards never match it, so ``comdrive/**`` receives
nothing. Subscribe to ``comdrive/@v1/**`` (see :func:`wildcard`) to see every topic.
``<vehicle>`` lets several stacks share one zenoh network; the default is ``ego``.

:data:`TOPICS` is the registry of every topic on the bus, with its message type, rate,
producer and consumers; :func:`markdown_table` renders it for the README. Each entry carries
its message class. This module imports no zenoh.
"""

from __future__ import annotations

import dataclasses
import re

import msgspec

from services.common.contract.scene import Control, EpisodeSummary, SceneState
from services.common.contract.camera import CameraFrame
from services.common.contract.plan import PlanMessage, WeightsInForce
from services.common.contract.style import Preference, StyleDecision, StyleStatus, WeightUpdate

#: Root of the versioned key space; ``@v1`` changes only with a breaking wire change.
ROOT = "comdrive/@v1"

#: Vehicle name used when none is configured.
DEFAULT_VEHICLE = "ego"

#: Chunk reserved for liveliness tokens; no service may be called that.
ALIVE_CHUNK = "alive"

_NAME_RE = re.compile(r"[a-z0-9_-]+")


class KeyExprError(ValueError):
    """A vehicle, service or topic name is not a valid key chunk."""


def check_name(kind: str, name: str) -> str:
    """Return ``name`` if it is a valid key chunk (``[a-z0-9_-]+``), else raise KeyExprError."""
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        raise KeyExprError(f"{kind} name {name!r} is invalid: use only [a-z0-9_-], at least one")
    return name


def _check_service(service: str) -> str:
    check_name("service", service)
    if service == ALIVE_CHUNK:
        raise KeyExprError(f"service name {service!r} is reserved for liveliness tokens")
    return service


def key(vehicle: str, service: str, topic: str) -> str:
    """``comdrive/@v1/<vehicle>/<service>/<topic>``, every part validated."""
    check_name("vehicle", vehicle)
    _check_service(service)
    check_name("topic", topic)
    return f"{ROOT}/{vehicle}/{service}/{topic}"


def alive_key(vehicle: str, service: str) -> str:
    """Liveliness token key of ``service``: ``comdrive/@v1/<vehicle>/alive/<service>``."""
    check_name("vehicle", vehicle)
    _check_service(service)
    return f"{ROOT}/{vehicle}/{ALIVE_CHUNK}/{service}"


def alive_pattern(vehicle: str) -> str:
    """Key expression matching every liveliness token of ``vehicle``."""
    check_name("vehicle", vehicle)
    return f"{ROOT}/{vehicle}/{ALIVE_CHUNK}/*"


def service_from_alive_key(key_expr: str) -> str | None:
    """The service name of a liveliness key, or None if ``key_expr`` is not one."""
    parts = str(key_expr).split("/")
    if len(parts) != 5 or "/".join(parts[:2]) != ROOT or parts[3] != ALIVE_CHUNK:
        return None
    return parts[4] if _NAME_RE.fullmatch(parts[4]) else None


def wildcard(vehicle: str | None = None) -> str:
    """Every ComDrive key (``comdrive/@v1/**``), or every key of one vehicle."""
    if vehicle is None:
        return f"{ROOT}/**"
    check_name("vehicle", vehicle)
    return f"{ROOT}/{vehicle}/**"


@dataclasses.dataclass(frozen=True)
class Topic:
    """One registry entry: a publication (``kind="pub"``) or a queryable (``"queryable"``).

    ``name`` is ``<service>/<topic>``; ``service`` is the producing service (the key's
    service chunk); ``message`` is the ``msgspec.Struct`` class it carries (its name is in the
    encoding tag), so that a caller names the topic alone (``bus.publisher(STYLE_WEIGHTS)``); ``rate`` is human-readable (sim time in lockstep mode). ``event``: every
    message matters (publish with congestion control BLOCK, never dropped by the sender);
    periodic state topics are not events, a newer sample supersedes a lost one.
    """

    service: str
    topic: str
    message: type[msgspec.Struct]
    rate: str
    consumers: tuple[str, ...]
    description: str
    kind: str = "pub"
    event: bool = False

    def __post_init__(self) -> None:
        _check_service(self.service)
        check_name("topic", self.topic)
        if self.kind not in ("pub", "queryable"):
            raise KeyExprError(f"topic {self.name}: kind must be pub or queryable")

    @property
    def message_type(self) -> str:
        """The class name of :attr:`message`, as the encoding tag carries it."""
        return self.message.__name__

    @property
    def name(self) -> str:
        """``<service>/<topic>``, the registry key."""
        return f"{self.service}/{self.topic}"

    @property
    def producer(self) -> str:
        """The service that publishes (or answers) this topic."""
        return self.service

    def key(self, vehicle: str = DEFAULT_VEHICLE) -> str:
        """The full key expression of this topic for ``vehicle``."""
        return key(vehicle, self.service, self.topic)


#: The topics, each named once (``<SERVICE>_<TOPIC>``); pass one to the bus, which takes its key
#: for the bus's vehicle and its message class.
SIM_SCENE = Topic("sim", "scene", SceneState, "10 Hz", ("planner", "style", "viz"),
    "World state of one sim step: ego, agents, lanes, target, sim time.")
SIM_CAMERA = Topic("sim", "camera", CameraFrame, "~1 Hz", ("style", "viz"),
    "Rendered front view as one JPEG (560x560 by default).")
SIM_CAMERA_LATEST = Topic("sim", "camera_latest", CameraFrame, "on request", ("style",),
    "Queryable: the newest camera frame.", kind="queryable")
SIM_EPISODE = Topic("sim", "episode", EpisodeSummary, "per episode", ("eval", "viz"),
    "End-of-episode outcome: steps, crash, off-road, deadline misses.", event=True)
PLANNER_CONTROL = Topic("planner", "control", Control, "10 Hz", ("sim",),
    "Acceleration and steering answering the scene of the same step.")
PLANNER_PLAN = Topic("planner", "plan", PlanMessage, "10 Hz", ("viz", "eval"),
    "All candidates, their per-term costs (incl. C_total) and the selected one.")
PLANNER_WEIGHTS = Topic("planner", "weights", WeightsInForce, "on request", ("style", "viz", "eval"),
    "Queryable: the scorer weights the planner applies now.", kind="queryable")
STYLE_DECISION = Topic("style", "decision", StyleDecision, "0.2 Hz (every 5 s)", ("viz", "eval"),
    "Every VLM answer, accepted or rejected, with prompt hash and latency.", event=True)
STYLE_WEIGHTS = Topic("style", "weights", WeightUpdate, "0.2 Hz (every 5 s)", ("planner", "viz"),
    "Accepted adjustment set (reset-then-adjust from base weights).", event=True)
STYLE_STATUS = Topic("style", "status", StyleStatus, "every tick (5 s)", ("eval", "viz"),
    "Style-stream counters: ticks, requests, skipped ticks, abandoned requests.")

PASSENGER_PREFERENCE = Topic("passenger", "preference", Preference, "on change", ("style",),
    "The passenger's preference (\"relaxed\", \"in a hurry\"), into the style prompt.", event=True)

_ENTRIES: tuple[Topic, ...] = (SIM_SCENE, SIM_CAMERA, SIM_CAMERA_LATEST, SIM_EPISODE, PLANNER_CONTROL,
                               PLANNER_PLAN, PLANNER_WEIGHTS, STYLE_DECISION, STYLE_WEIGHTS, STYLE_STATUS,
                               PASSENGER_PREFERENCE)

#: Registry of every topic, by ``<service>/<topic>`` name.
TOPICS: dict[str, Topic] = {t.name: t for t in _ENTRIES}


def topic_key(name: str, vehicle: str = DEFAULT_VEHICLE) -> str:
    """Full key of the registered topic ``name`` (e.g. ``"sim/scene"``) for ``vehicle``."""
    try:
        return TOPICS[name].key(vehicle)
    except KeyError:
        raise KeyExprError(
            f"unknown topic {name!r} (known: {', '.join(sorted(TOPICS))})"
        ) from None


def topic_for_key(key_expr: str) -> Topic | None:
    """The registry entry whose key (for any vehicle) is ``key_expr``, or None."""
    parts = str(key_expr).split("/")
    if len(parts) != 5 or "/".join(parts[:2]) != ROOT:
        return None
    return TOPICS.get(f"{parts[3]}/{parts[4]}")


def markdown_table(vehicle: str = DEFAULT_VEHICLE) -> str:
    """The registry as a Markdown table (topic, key, type, rate, producer, consumers)."""
    rows = [
        "| topic | key | type | rate | producer | consumers |",
        "|---|---|---|---|---|---|",
    ]
    for t in _ENTRIES:
        label = t.name + (" (queryable)" if t.kind == "queryable" else "")
        rows.append(
            f"| {label} | `{t.key(vehicle)}` | `{t.message_type}` | {t.rate} | "
            f"{t.producer} | {', '.join(t.consumers)} |"
        )
    rows.append(
        f"| alive/&lt;service&gt; | `{ROOT}/{vehicle}/{ALIVE_CHUNK}/<service>` | "
        "liveliness token | while running | every service | launcher |"
    )
    return "\n".join(rows) + "\n"
