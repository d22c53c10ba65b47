"""The zenoh bus: session set-up, typed pub/sub, queryables, liveliness, clean shutdown.

This is the only module (besides each service's ``service.py``) that imports zenoh; the
rest of the code sees typed messages only. Keys come from :mod:`services.common.keyexprs`.

Wire format
-----------
Every payload is a ``msgspec.Struct`` encoded as msgpack; its zenoh encoding is
``application/msgpack;<TypeName>/v<SCHEMA_VERSION>``. A receiver checks the tag, then
decodes and validates the payload (``__post_init__`` rejects NaN and bad shapes). A sample
that fails is dropped, counted per subscription and per kind (:data:`DROP_KINDS`), and
logged once per kind; it never raises into a service.

Threading
---------
zenoh-python runs each callback in its own Python thread fed by zenoh. Our callbacks never
block and never call zenoh beyond reading the sample: they decode (bounded CPU work,
proportional to the payload), then append to an in-process buffer under a lock held for
O(1) work, and notify. Everything slower (user callbacks, queryable handlers, query
replies) runs in a worker thread owned by this module. The zenoh ``RingChannel`` /
``FifoChannel`` handlers are not used because their ``recv`` takes no timeout, which
:meth:`Latest.wait` and :meth:`Queue.get` need; :class:`Latest` is the same ring of one,
with a condition variable.

Transport
---------
Default: peer mode, multicast scouting off, on loopback. The launcher's session listens on
one endpoint (:data:`DEFAULT_ENDPOINT`); every other session listens on a random loopback
port and connects to it (gossip then lets peers find each other). A JSON5 file given by
``--zenoh-config`` or ``$ZENOH_CONFIG`` replaces these defaults entirely (e.g.
``deploy/zenoh-client.json5`` for a zenohd router); explicit listen/connect override it.

Never fork a process after :func:`open_session`; start other processes with ``subprocess``.
"""

from __future__ import annotations

import argparse
import atexit
import collections
import dataclasses
import json
import logging
import os
import re
import signal
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any, Generic, TypeVar

import msgspec
import zenoh

from services.common import keyexprs, wire
from services.common.messages import SCHEMA_VERSION

log = logging.getLogger(__name__)

T = TypeVar("T", bound=msgspec.Struct)

#: MIME part of every ComDrive encoding tag.
MIME = "application/msgpack"

#: The launcher's listening endpoint; every other process connects to it by default.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

#: Environment variable naming a zenoh JSON5 configuration file.
ENV_CONFIG = "ZENOH_CONFIG"

#: Environment variable the launcher sets for its children: its own pid. A service started
#: with it stops (as on SIGTERM) once its parent is no longer that process, so a launcher
#: killed with SIGKILL leaves no service running (see :func:`watch_parent`).
ENV_PARENT_PID = "COMDRIVE_PARENT_PID"

#: How often :func:`watch_parent` looks at the parent pid (seconds).
PARENT_POLL_S = 0.5

#: Why a received sample was dropped:
#: ``encoding`` not application/msgpack with a schema; ``type`` schema names another type;
#: ``version`` other schema version; ``malformed`` not msgpack; ``invalid`` msgpack but not a
#: valid message (wrong fields/types, NaN, bad shape); ``delete`` a DELETE sample;
#: ``overflow`` evicted from a full queue before it was read; ``error`` anything else.
DROP_KINDS: tuple[str, ...] = (
    "encoding", "type", "version", "oversize", "malformed", "invalid", "delete", "overflow", "error",
)

_LISTEN_ANY_LOOPBACK = "tcp/127.0.0.1:0"

#: Buses not yet closed. A process that exits with a session still open hangs: zenoh-python
#: runs callbacks on non-daemon threads ("pyo3-closure"), which the interpreter joins at exit,
#: *before* ``atexit`` handlers run (checked with eclipse-zenoh 1.10.2). So the safety net
#: below closes leftover buses from ``threading._register_atexit``, which runs before that
#: join (the hook concurrent.futures uses); services should still close their bus.
_OPEN_BUSES: set[Bus] = set()


def _close_open_buses() -> None:
    for bus in list(_OPEN_BUSES):
        log.debug("closing a bus left open at exit")
        bus.close(join_timeout_s=0.2)


_register_exit_hook = getattr(threading, "_register_atexit", atexit.register)
_register_exit_hook(_close_open_buses)


class BusError(RuntimeError):
    """The bus could not be opened or used; the message is one line meant for the user."""


class BusConfigError(BusError):
    """A zenoh configuration (file or endpoint) was rejected."""


class DecodeFailure(ValueError):
    """A payload was rejected; ``kind`` is one of :data:`DROP_KINDS`."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind
        self.detail = detail


#: serde's rendering of a JSON5 error inside a zenoh error: the message and its location.
_SERDE_ERROR = re.compile(
    r'(?:JSON error: |Json5Err\()?Message \{ msg: "(?P<msg>(?:[^"\\]|\\.)*)", '
    r"location: (?:Some\(Location \{ line: (?P<line>\d+), column: (?P<col>\d+) \}\)|None) \}\)?"
)


def _one_line(error: BaseException | str) -> str:
    """zenoh errors span lines, wrap serde's ``Message { msg, location }`` and cite a Rust
    source path: keep the useful part (``line L, column C: msg``)."""
    text = " ".join(str(error).split())

    def serde(match: re.Match[str]) -> str:
        msg = match["msg"].replace('\\"', '"')
        return f"line {match['line']}, column {match['col']}: {msg}" if match["line"] else msg

    text = _SERDE_ERROR.sub(serde, text)
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", text).rstrip()


# --------------------------------------------------------------------------------- codec
def encoding_tag(msg_type: type[msgspec.Struct]) -> str:
    """``application/msgpack;<TypeName>/v<SCHEMA_VERSION>`` for ``msg_type``."""
    return f"{MIME};{msg_type.__name__}/v{SCHEMA_VERSION}"


_ENCODER = msgspec.msgpack.Encoder()


def encode(msg: msgspec.Struct) -> tuple[bytes, str]:
    """Payload bytes and encoding tag of ``msg``."""
    return _ENCODER.encode(msg), encoding_tag(type(msg))


#: Largest payload accepted for a message type, checked before decoding (kind "oversize").
#: Messages carrying a JPEG get the image limit plus room for their other fields; every other
#: message is small (a dense scene with lane geometry is ~60 kB).
MAX_PAYLOAD_BYTES = 1024 * 1024
IMAGE_PAYLOAD_BYTES = wire.MAX_IMAGE_BYTES + 64 * 1024


#: zenoh's own receive limit (``transport/link/rx/max_message_size``, 1 GiB by default): the
#: largest payload any ComDrive message may have plus room for zenoh's framing, so a peer
#: cannot make this process buffer a gigabyte before our size check even sees it.
ZENOH_RX_MAX_MESSAGE_BYTES = IMAGE_PAYLOAD_BYTES + 64 * 1024


class PayloadTooLarge(ValueError):
    """A message to publish is larger than its type's payload limit (never sent)."""


def payload_limit(msg_type: type) -> int:
    """Bytes a payload of ``msg_type`` may have."""
    fields = getattr(msg_type, "__struct_fields__", ())
    return IMAGE_PAYLOAD_BYTES if "jpeg" in fields else MAX_PAYLOAD_BYTES


def encode_checked(msg: msgspec.Struct) -> bytes:
    """``msg`` encoded, refused (:class:`PayloadTooLarge`) past its type's payload limit: an
    image is checked before encoding (it alone would be over), the payload as encoded."""
    limit = payload_limit(type(msg))
    jpeg = getattr(msg, "jpeg", None)
    if isinstance(jpeg, (bytes, bytearray)) and len(jpeg) > limit:
        raise PayloadTooLarge(f"{type(msg).__name__}: image of {len(jpeg)} bytes, over the {limit} bytes limit")
    payload = _ENCODER.encode(msg)
    if len(payload) > limit:
        raise PayloadTooLarge(f"{type(msg).__name__}: {len(payload)} bytes, over the {limit} bytes limit")
    return payload


class Codec(Generic[T]):
    """Checks the encoding tag and size, then decodes + validates payloads of one message type."""

    def __init__(self, msg_type: type[T]) -> None:
        self.msg_type = msg_type
        self.tag = encoding_tag(msg_type)
        self.max_bytes = payload_limit(msg_type)
        self._decoder = msgspec.msgpack.Decoder(msg_type)

    def decode(self, payload: bytes, encoding: str) -> T:
        """The decoded message, or raise :class:`DecodeFailure` saying why not."""
        if len(payload) > self.max_bytes:
            raise DecodeFailure(
                "oversize", f"{len(payload)} bytes, over the {self.max_bytes} bytes of a "
                            f"{self.msg_type.__name__}")
        if encoding != self.tag:
            mime, _, schema = encoding.partition(";")
            if mime != MIME or not schema:
                raise DecodeFailure("encoding", f"encoding {encoding!r}, expected {self.tag!r}")
            name, _, version = schema.rpartition("/v")
            if name != self.msg_type.__name__:
                raise DecodeFailure(
                    "type", f"type {name or schema!r}, expected {self.msg_type.__name__}"
                )
            raise DecodeFailure("version", f"schema {schema!r}, expected v{SCHEMA_VERSION}")
        try:
            return self._decoder.decode(payload)
        except msgspec.ValidationError as err:
            raise DecodeFailure("invalid", str(err)) from None
        except msgspec.DecodeError as err:
            raise DecodeFailure("malformed", str(err)) from None


def decode(msg_type: type[T], payload: bytes, encoding: str) -> T:
    """Decode one payload without a bus (tools, tests); raises :class:`DecodeFailure`."""
    return Codec(msg_type).decode(payload, encoding)


class DropCounter:
    """Counts dropped samples per kind and logs the first of each kind (thread-safe)."""

    def __init__(self, where: str) -> None:
        self.where = where
        self._lock = threading.Lock()
        self._counts: collections.Counter[str] = collections.Counter()

    def count(self, kind: str, detail: str) -> None:
        with self._lock:
            self._counts[kind] += 1
            first = self._counts[kind] == 1
        if first:
            log.warning(
                "dropped a message on %s (%s): %s; further %s drops are only counted",
                self.where, kind, detail, kind,
            )

    @property
    def counts(self) -> dict[str, int]:
        """Drops so far, by kind (kinds with no drop are absent)."""
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())


def _check_key(key_expr: str) -> str:
    if not isinstance(key_expr, str) or not key_expr.startswith(keyexprs.ROOT + "/"):
        raise ValueError(f"key {key_expr!r} is outside {keyexprs.ROOT}/ (build it with keyexprs)")
    return key_expr


def _check_registry(key_expr: str, msg_type: type[msgspec.Struct]) -> None:
    topic = keyexprs.topic_for_key(key_expr)
    if topic is not None and topic.message_type != msg_type.__name__:
        raise TypeError(
            f"{topic.name} carries {topic.message_type}, not {msg_type.__name__} "
            "(see services.common.keyexprs.TOPICS)"
        )


# ---------------------------------------------------------------------------- publishers
class Publisher(Generic[T]):
    """Publishes messages of one type on one key. Create with :meth:`Bus.publisher`."""

    def __init__(self, bus: Bus, key_expr: str, msg_type: type[T], block: bool) -> None:
        self.key = key_expr
        self.msg_type = msg_type
        self.tag = encoding_tag(msg_type)
        self.sent = 0
        self.refused = 0  # messages over the payload limit, not sent
        self._bus = bus
        self._failed_once = False
        self._refused_once = False
        self._zpub = bus._session.declare_publisher(
            key_expr,
            encoding=zenoh.Encoding(MIME).with_schema(f"{msg_type.__name__}/v{SCHEMA_VERSION}"),
            congestion_control=(
                zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
            ),
        )

    @property
    def matched(self) -> bool:
        """Whether some subscriber currently matches this key (False once closed)."""
        if self._bus.closed:
            return False
        try:
            status = self._zpub.matching_status  # a MatchingStatus in 1.10 (the stub says bool)
            return bool(getattr(status, "matching", status))
        except zenoh.ZError:
            return False

    def put(self, msg: T) -> bool:
        """Encode and publish ``msg``; False (logged) if the bus is closed or zenoh refused.

        Raises TypeError if ``msg`` is not of this publisher's type (a programming error).
        """
        if type(msg) is not self.msg_type:
            raise TypeError(
                f"{self.key} publishes {self.msg_type.__name__}, got {type(msg).__name__}"
            )
        if self._bus.closed:
            log.debug("not publishing on %s: bus closed", self.key)
            return False
        try:
            payload = encode_checked(msg)
        except PayloadTooLarge as err:  # a receiver would drop it: never sent
            self.refused += 1
            if not self._refused_once:
                self._refused_once = True
                log.warning("not publishing on %s: %s", self.key, err)
            return False
        try:
            self._zpub.put(payload)  # encoding tag set on the publisher
        except zenoh.ZError as err:
            if not self._failed_once:
                self._failed_once = True
                log.warning("publishing on %s failed: %s", self.key, _one_line(err))
            return False
        self.sent += 1
        return True


# --------------------------------------------------------------------------- subscribers
class Subscription(Generic[T]):
    """Base of the typed subscribers: decodes on receipt, counts, hands off to a buffer.

    ``received``: samples seen; ``accepted``: decoded and valid; :attr:`dropped`: by kind.
    Invariant: ``received == accepted + dropped - dropped["overflow"]``.
    """

    def __init__(self, bus: Bus, key_expr: str, msg_type: type[T]) -> None:
        self.key = key_expr
        self.msg_type = msg_type
        self.received = 0
        self.accepted = 0
        self._codec = Codec(msg_type)
        self._drops = DropCounter(f"{key_expr} [{msg_type.__name__}]")
        self._cond = threading.Condition(threading.Lock())
        self._closed = False
        self._zsub = bus._session.declare_subscriber(key_expr, self._on_sample)

    # Runs on a zenoh callback thread: must not block and must not call zenoh.
    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                raise DecodeFailure("delete", "DELETE sample")
            size = len(sample.payload)
            if size > self._codec.max_bytes:  # before copying it out of zenoh
                raise DecodeFailure("oversize", f"{size} bytes, over the {self._codec.max_bytes} bytes "
                                                f"of a {self.msg_type.__name__}")
            msg = self._codec.decode(sample.payload.to_bytes(), str(sample.encoding))
        except DecodeFailure as failure:
            with self._cond:
                self.received += 1
            self._drops.count(failure.kind, failure.detail)
            return
        except Exception as err:  # noqa: BLE001 - nothing may escape into zenoh
            with self._cond:
                self.received += 1
            self._drops.count("error", repr(err))
            return
        evicted = False
        with self._cond:
            self.received += 1
            self.accepted += 1
            evicted = self._deliver(msg)
            self._cond.notify_all()
        if evicted:
            self._drops.count("overflow", "queue full, oldest message evicted")

    def _deliver(self, msg: T) -> bool:
        """Store ``msg`` (called with the lock held); True if an older message was evicted."""
        raise NotImplementedError

    @property
    def dropped(self) -> dict[str, int]:
        """Dropped samples by kind (see :data:`DROP_KINDS`)."""
        return self._drops.counts

    def _close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class Latest(Subscription[T]):
    """Ring of one for "latest state" topics (scene, control): only the newest is kept."""

    def __init__(self, bus: Bus, key_expr: str, msg_type: type[T]) -> None:
        self._value: T | None = None
        self._fresh = False
        super().__init__(bus, key_expr, msg_type)

    def _deliver(self, msg: T) -> bool:
        self._value = msg
        self._fresh = True
        return False

    def get(self) -> T | None:
        """The newest message not yet returned by get/wait, or None (never blocks)."""
        with self._cond:
            if not self._fresh:
                return None
            self._fresh = False
            return self._value

    def wait(self, timeout_s: float | None = None) -> T | None:
        """Like :meth:`get`, but wait up to ``timeout_s`` seconds for a new message."""
        with self._cond:
            self._cond.wait_for(lambda: self._fresh or self._closed, timeout_s)
            if not self._fresh:
                return None
            self._fresh = False
            return self._value

    def peek(self) -> T | None:
        """The newest message ever received (returned or not), or None."""
        with self._cond:
            return self._value


class Queue(Subscription[T]):
    """FIFO hand-off of up to ``maxsize`` messages; when full the oldest is evicted (counted)."""

    def __init__(self, bus: Bus, key_expr: str, msg_type: type[T], maxsize: int = 64) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        self.maxsize = maxsize
        self._items: collections.deque[T] = collections.deque()
        super().__init__(bus, key_expr, msg_type)

    def _deliver(self, msg: T) -> bool:
        evicted = len(self._items) >= self.maxsize
        if evicted:
            self._items.popleft()
        self._items.append(msg)
        return evicted

    def get(self, timeout_s: float | None = 0.0) -> T | None:
        """The oldest queued message; waits up to ``timeout_s`` s (None: until one or close)."""
        with self._cond:
            self._cond.wait_for(lambda: bool(self._items) or self._closed, timeout_s)
            return self._items.popleft() if self._items else None

    def drain(self) -> list[T]:
        """Every queued message, oldest first, without waiting."""
        with self._cond:
            items = list(self._items)
            self._items.clear()
            return items

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


class CallbackSubscription(Queue[T]):
    """Calls ``callback(msg)`` for each message, in order, on a worker thread of its own.

    The callback may block or use the bus (it is not a zenoh thread); an exception it raises
    is logged and counted in ``callback_errors``, and the next message is still delivered.
    """

    def __init__(
        self, bus: Bus, key_expr: str, msg_type: type[T],
        callback: Callable[[T], Any], maxsize: int = 64,
    ) -> None:
        self.callback = callback
        self.callback_errors = 0
        super().__init__(bus, key_expr, msg_type, maxsize)
        self._thread = threading.Thread(
            target=self._run, name=f"bus-cb {key_expr}", daemon=True
        )
        self._thread.start()

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: bool(self._items) or self._closed)
                if self._closed:
                    return
                msg = self._items.popleft()
            try:
                self.callback(msg)
            except Exception:  # noqa: BLE001 - a bad message handler must not stop delivery
                self.callback_errors += 1
                if self.callback_errors == 1:
                    log.exception(
                        "callback for %s raised; later errors are only counted", self.key
                    )

    def _join(self, timeout_s: float) -> None:
        if self._thread is not threading.current_thread():
            self._thread.join(timeout_s)


# ---------------------------------------------------------------------------- queryables
class Queryable:
    """Answers queries on one key with ``handler()``, run on a worker thread (not zenoh's).

    ``handler`` returns the ``msgspec.Struct`` to reply with, or None for "nothing yet"
    (the querier then gets no value). An exception in it is logged and replied as an error.
    """

    def __init__(
        self, bus: Bus, key_expr: str, handler: Callable[[], msgspec.Struct | None],
        maxsize: int = 16,
    ) -> None:
        self.key = key_expr
        self.handler = handler
        self.answered = 0
        self._topic = keyexprs.topic_for_key(key_expr)
        self._drops = DropCounter(f"queryable {key_expr}")
        self._pending: collections.deque[zenoh.Query] = collections.deque(maxlen=maxsize)
        self._cond = threading.Condition(threading.Lock())
        self._closed = False
        self._zq = bus._session.declare_queryable(key_expr, self._on_query)
        self._thread = threading.Thread(target=self._run, name=f"bus-q {key_expr}", daemon=True)
        self._thread.start()

    # Runs on a zenoh callback thread: only hands the query to the worker.
    def _on_query(self, query: zenoh.Query) -> None:
        with self._cond:
            full = len(self._pending) == self._pending.maxlen
            self._pending.append(query)  # a full deque drops the oldest query (finalised)
            self._cond.notify_all()
        if full:
            self._drops.count("overflow", "too many pending queries, oldest dropped")

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: bool(self._pending) or self._closed)
                if self._closed:
                    self._pending.clear()
                    return
                query = self._pending.popleft()
            try:
                self._answer(query)
            finally:
                try:
                    query.drop()
                except Exception:  # noqa: BLE001 - already finalised or session closed
                    pass

    def _answer(self, query: zenoh.Query) -> None:
        try:
            msg = self.handler()
        except Exception as err:  # noqa: BLE001
            log.exception("queryable %s: handler raised", self.key)
            self._reply_err(query, f"handler error: {err}")
            return
        if msg is None:
            self._reply_err(query, "no data yet")
            return
        if self._topic is not None and type(msg).__name__ != self._topic.message_type:
            log.error(
                "queryable %s: handler returned %s, registry says %s",
                self.key, type(msg).__name__, self._topic.message_type,
            )
            self._reply_err(query, "server error: wrong reply type")
            return
        try:
            payload, tag = encode_checked(msg), encoding_tag(type(msg))
        except PayloadTooLarge as err:
            log.error("queryable %s: %s", self.key, err)
            self._reply_err(query, "server error: reply too large")
            return
        try:
            query.reply(self.key, payload, encoding=tag)
            self.answered += 1
        except zenoh.ZError as err:
            log.debug("queryable %s: reply failed: %s", self.key, _one_line(err))

    def _reply_err(self, query: zenoh.Query, text: str) -> None:
        try:
            query.reply_err(text.encode(), encoding="text/plain")
        except zenoh.ZError as err:
            log.debug("queryable %s: error reply failed: %s", self.key, _one_line(err))

    def _close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def _join(self, timeout_s: float) -> None:
        if self._thread is not threading.current_thread():
            self._thread.join(timeout_s)


# ---------------------------------------------------------------------------- liveliness
@dataclasses.dataclass(frozen=True)
class AliveEvent:
    """A service's liveliness token appeared (``alive``) or went away; ``time_s`` monotonic."""

    service: str
    alive: bool
    time_s: float


class AliveWatch:
    """Tracks the services of one vehicle through their liveliness tokens.

    Tokens already present are reported on creation; a service whose process dies (or
    closes its session) is reported as gone within zenoh's lease time (seconds).
    """

    def __init__(self, bus: Bus, vehicle: str, max_events: int = 1024) -> None:
        self.vehicle = vehicle
        self._alive: set[str] = set()
        self._seen: set[str] = set()
        self._events: collections.deque[AliveEvent] = collections.deque(maxlen=max_events)
        self._cond = threading.Condition(threading.Lock())
        self._closed = False
        self._zsub = bus._session.liveliness().declare_subscriber(
            keyexprs.alive_pattern(vehicle), self._on_sample, history=True
        )

    # Runs on a zenoh callback thread: O(1) bookkeeping only.
    def _on_sample(self, sample: zenoh.Sample) -> None:
        service = keyexprs.service_from_alive_key(str(sample.key_expr))
        if service is None:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            if alive:
                self._alive.add(service)
                self._seen.add(service)
            else:
                self._alive.discard(service)
            self._events.append(AliveEvent(service, alive, time.monotonic()))
            self._cond.notify_all()

    def alive(self) -> set[str]:
        """Services whose token is present now."""
        with self._cond:
            return set(self._alive)

    def gone(self) -> set[str]:
        """Services that were seen alive and whose token has since gone away."""
        with self._cond:
            return self._seen - self._alive

    def wait_for(self, services: Iterable[str], timeout_s: float) -> set[str]:
        """Wait up to ``timeout_s`` s for all ``services`` to be alive; return the missing ones."""
        wanted = set(services)
        with self._cond:
            self._cond.wait_for(lambda: wanted <= self._alive or self._closed, timeout_s)
            return wanted - self._alive

    def next_event(self, timeout_s: float | None = 0.0) -> AliveEvent | None:
        """The oldest unread appear/disappear event, waiting up to ``timeout_s`` s."""
        with self._cond:
            self._cond.wait_for(lambda: bool(self._events) or self._closed, timeout_s)
            return self._events.popleft() if self._events else None

    def _close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class AliveToken:
    """This process's liveliness token for one service; gone when undeclared or the bus closes."""

    def __init__(self, bus: Bus, service: str) -> None:
        self.service = service
        self.key = keyexprs.alive_key(bus.vehicle, service)
        self._token = bus._session.liveliness().declare_token(self.key)

    def undeclare(self) -> None:
        try:
            self._token.undeclare()
        except zenoh.ZError:
            pass


# -------------------------------------------------------------------------------- config
@dataclasses.dataclass(frozen=True)
class BusConfig:
    """How a session is opened. ``config_path`` set: that JSON5 file is the base config.

    Without a file: peer mode, multicast scouting off, ``listen`` endpoints (default a random
    loopback port) and ``connect`` endpoints (default :data:`DEFAULT_ENDPOINT`, unless this
    process is the one listening on a fixed endpoint).
    """

    vehicle: str = keyexprs.DEFAULT_VEHICLE
    config_path: str | None = None
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None

    @classmethod
    def resolve(
        cls,
        config_path: str | None = None,
        listen: str | None = None,
        connect: Sequence[str] | None = None,
        vehicle: str = keyexprs.DEFAULT_VEHICLE,
    ) -> BusConfig:
        """Apply the defaults: ``$ZENOH_CONFIG`` when no path is given, then the endpoints."""
        keyexprs.check_name("vehicle", vehicle)
        path = config_path or os.environ.get(ENV_CONFIG) or None
        listen_eps = (listen,) if listen else None
        connect_eps = tuple(connect) if connect is not None else None
        if path is None:
            if listen_eps is None:
                listen_eps = (_LISTEN_ANY_LOOPBACK,)
            if connect_eps is None:
                connect_eps = () if listen else (DEFAULT_ENDPOINT,)
        return cls(vehicle=vehicle, config_path=path, listen=listen_eps, connect=connect_eps)

    def to_zenoh(self) -> zenoh.Config:
        """The zenoh configuration; raises :class:`BusConfigError` with one clear line."""
        if self.config_path is not None:
            if not os.path.isfile(self.config_path):
                raise BusConfigError(f"zenoh config file {self.config_path!r} not found")
            try:
                config = zenoh.Config.from_file(self.config_path)
            except zenoh.ZError as err:
                raise BusConfigError(
                    f"zenoh config file {self.config_path!r} is invalid: {_one_line(err)}"
                ) from None
        else:
            config = zenoh.Config.from_json5(json.dumps({
                "mode": "peer",
                "scouting": {"multicast": {"enabled": False}},
            }))
        try:  # zenoh's receive limit: ours, unless the file already sets a smaller one
            configured = int(json.loads(config.get_json("transport/link/rx/max_message_size")))
        except (zenoh.ZError, ValueError, TypeError):
            configured = None
        if configured is None or configured > ZENOH_RX_MAX_MESSAGE_BYTES:
            config.insert_json5("transport/link/rx/max_message_size", str(ZENOH_RX_MAX_MESSAGE_BYTES))
        for field, endpoints in (("listen", self.listen), ("connect", self.connect)):
            if endpoints is None:
                continue
            try:
                config.insert_json5(f"{field}/endpoints", json.dumps(list(endpoints)))
            except zenoh.ZError as err:
                raise BusConfigError(
                    f"bad zenoh {field} endpoints {list(endpoints)}: {_one_line(err)}"
                ) from None
        return config

    def describe(self) -> str:
        """One line for logs: where the config came from and the endpoints."""
        base = f"file {self.config_path}" if self.config_path else "peer/loopback defaults"
        return f"{base}, listen {list(self.listen or [])}, connect {list(self.connect or [])}"


def open_session(
    config_path: str | None = None,
    listen: str | None = None,
    connect: list[str] | None = None,
    *,
    vehicle: str = keyexprs.DEFAULT_VEHICLE,
) -> Bus:
    """Open a zenoh session and wrap it in a :class:`Bus`.

    ``listen``: the one endpoint this process listens on (the launcher's, e.g.
    ``tcp/127.0.0.1:7447``); ``connect``: endpoints to connect to. ``config_path`` (or
    ``$ZENOH_CONFIG``): a zenoh JSON5 file for anything else. Raises :class:`BusConfigError`
    / :class:`BusError` with one line on a bad file, a bad endpoint or a busy port.
    """
    config = BusConfig.resolve(config_path, listen, connect, vehicle)
    zconfig = config.to_zenoh()
    try:
        session = zenoh.open(zconfig)
    except zenoh.ZError as err:
        raise BusError(
            f"cannot open zenoh session ({config.describe()}): {_one_line(err)}"
        ) from None
    log.info("zenoh session %s open: %s", session.zid(), config.describe())
    return Bus(session, config)


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--vehicle``, ``--zenoh-config``, ``--zenoh-listen``, ``--zenoh-connect``."""
    group = parser.add_argument_group("bus")
    group.add_argument("--vehicle", default=keyexprs.DEFAULT_VEHICLE,
                       help="vehicle name in every key (default: %(default)s)")
    group.add_argument("--zenoh-config", metavar="FILE", default=None,
                       help=f"zenoh JSON5 config file (default: ${ENV_CONFIG}, "
                            "else peer on loopback)")
    group.add_argument("--zenoh-listen", metavar="ENDPOINT", default=None,
                       help="endpoint to listen on (the launcher's; others connect to it)")
    group.add_argument("--zenoh-connect", metavar="ENDPOINT", action="append", default=None,
                       help=f"endpoint to connect to, repeatable (default: {DEFAULT_ENDPOINT})")


def open_from_args(args: argparse.Namespace) -> Bus:
    """:func:`open_session` from the options of :func:`add_bus_arguments`."""
    return open_session(
        args.zenoh_config, args.zenoh_listen, args.zenoh_connect, vehicle=args.vehicle
    )


def run_service(args: argparse.Namespace, name: str, build: Callable[[Bus], Any]) -> int:
    """A service's life on the bus, the same for every service: open the session (a bad
    config or endpoint is one line), ``build(bus)`` the service (it has ``stop``, a
    threading.Event, and ``run() -> int``), stop on SIGINT/SIGTERM (or when the launcher that
    started it is gone), declare its liveliness token, run it, and close the session."""
    try:
        bus = open_from_args(args)
    except BusError as exc:
        raise SystemExit(f"comdrive {name}: {exc}") from None
    try:
        service = build(bus)
        install_signal_handlers(service.stop)
        bus.declare_alive(name)
        return service.run()
    finally:
        bus.close()


# ----------------------------------------------------------------------------------- bus
class Bus:
    """A zenoh session with typed helpers. Create with :func:`open_session`; close it.

    Every entity declared through the bus is undeclared, and every worker thread stopped,
    by :meth:`close` (idempotent; also on ``with`` exit).
    """

    def __init__(self, session: zenoh.Session, config: BusConfig) -> None:
        self._session = session
        self.config = config
        self.vehicle = config.vehicle
        self._lock = threading.Lock()
        self._closed = False
        self._subs: list[Subscription[Any]] = []
        self._queryables: list[Queryable] = []
        self._watches: list[AliveWatch] = []
        self._tokens: list[AliveToken] = []  # a dropped zenoh token is undeclared: keep them
        self._query_drops = DropCounter("query replies")
        _OPEN_BUSES.add(self)

    # -- keys
    def key(self, service: str, topic: str) -> str:
        """``comdrive/@v1/<this vehicle>/<service>/<topic>``."""
        return keyexprs.key(self.vehicle, service, topic)

    def topic_key(self, name: str) -> str:
        """Key of the registered topic ``name`` (e.g. ``"sim/scene"``) for this vehicle."""
        return keyexprs.topic_key(name, self.vehicle)

    @property
    def closed(self) -> bool:
        return self._closed

    def _register(self, kind: str, item: Any) -> Any:
        with self._lock:
            if self._closed:
                raise BusError("bus is closed")
            getattr(self, kind).append(item)
        return item

    def _check_open(self) -> None:
        if self._closed:
            raise BusError("bus is closed")

    # -- pub/sub
    def publisher(
        self, key_expr: str, msg_type: type[T], *, block: bool | None = None
    ) -> Publisher[T]:
        """Typed publisher. ``block``: congestion control BLOCK (default: the registry's
        ``event`` flag, DROP for periodic state topics)."""
        self._check_open()
        _check_key(key_expr)
        _check_registry(key_expr, msg_type)
        if block is None:
            topic = keyexprs.topic_for_key(key_expr)
            block = bool(topic and topic.event)
        return Publisher(self, key_expr, msg_type, block)

    def latest(self, key_expr: str, msg_type: type[T]) -> Latest[T]:
        """Subscriber keeping only the newest message (ring of one)."""
        self._check_open()
        _check_key(key_expr)
        _check_registry(key_expr, msg_type)
        return self._register("_subs", Latest(self, key_expr, msg_type))

    def queue(self, key_expr: str, msg_type: type[T], maxsize: int = 64) -> Queue[T]:
        """Subscriber handing every message over in order (up to ``maxsize`` buffered)."""
        self._check_open()
        _check_key(key_expr)
        _check_registry(key_expr, msg_type)
        return self._register("_subs", Queue(self, key_expr, msg_type, maxsize))

    def subscribe(
        self, key_expr: str, msg_type: type[T], callback: Callable[[T], Any], maxsize: int = 64
    ) -> CallbackSubscription[T]:
        """Subscriber calling ``callback(msg)`` on a worker thread (never on zenoh's)."""
        self._check_open()
        _check_key(key_expr)
        _check_registry(key_expr, msg_type)
        return self._register(
            "_subs", CallbackSubscription(self, key_expr, msg_type, callback, maxsize)
        )

    def put_raw(self, key_expr: str, payload: bytes, encoding: str) -> None:
        """Publish bytes as they are, with any encoding string (tools and tests only)."""
        self._check_open()
        self._session.put(
            key_expr, payload, encoding=encoding,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    # -- queries
    def queryable(
        self, key_expr: str, handler: Callable[[], msgspec.Struct | None]
    ) -> Queryable:
        """Answer queries on ``key_expr`` with ``handler()`` (run on a worker thread)."""
        self._check_open()
        _check_key(key_expr)
        return self._register("_queryables", Queryable(self, key_expr, handler))

    def query(self, key_expr: str, msg_type: type[T], timeout_s: float = 1.0) -> T | None:
        """Ask the queryable(s) on ``key_expr``; the first valid reply, or None.

        Blocks the caller up to ``timeout_s`` seconds; never call it from a zenoh callback.
        """
        self._check_open()
        _check_key(key_expr)
        codec = Codec(msg_type)
        try:
            replies = self._session.get(key_expr, timeout=timeout_s)
            for reply in replies:
                sample = reply.ok
                if sample is None:
                    err = reply.err
                    log.debug("query %s: error reply %r", key_expr,
                              err.payload.to_bytes()[:200] if err is not None else None)
                    continue
                try:
                    return codec.decode(sample.payload.to_bytes(), str(sample.encoding))
                except DecodeFailure as failure:
                    self._query_drops.count(failure.kind, f"{key_expr}: {failure.detail}")
        except zenoh.ZError as err:
            log.warning("query %s failed: %s", key_expr, _one_line(err))
        return None

    # -- liveliness
    def declare_alive(self, service: str) -> AliveToken:
        """Declare this process's liveliness token ``comdrive/@v1/<vehicle>/alive/<service>``.

        The bus keeps the token until :meth:`AliveToken.undeclare` or :meth:`close`.
        """
        self._check_open()
        return self._register("_tokens", AliveToken(self, service))

    def watch_alive(self) -> AliveWatch:
        """Watch this vehicle's liveliness tokens (appear / go away)."""
        self._check_open()
        return self._register("_watches", AliveWatch(self, self.vehicle))

    def wait_alive(self, services: Iterable[str], timeout_s: float) -> set[str]:
        """Wait up to ``timeout_s`` s for every service's token; return the missing ones."""
        watch = AliveWatch(self, self.vehicle)
        try:
            return watch.wait_for(services, timeout_s)
        finally:
            watch._close()
            try:
                watch._zsub.undeclare()
            except zenoh.ZError:
                pass

    # -- diagnostics
    def dropped(self) -> dict[str, dict[str, int]]:
        """Dropped samples by key and kind, summed over this bus's subscribers and queries."""
        totals: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
        with self._lock:
            subs = list(self._subs)
            queryables = list(self._queryables)
        for sub in subs:
            totals[sub.key].update(sub.dropped)
        for q in queryables:
            totals[q.key].update(q._drops.counts)
        if self._query_drops.total:
            totals["<query replies>"].update(self._query_drops.counts)
        return {k: dict(v) for k, v in totals.items() if v}

    # -- shutdown
    def close(self, join_timeout_s: float = 1.0) -> None:
        """Stop worker threads and close the session (idempotent, safe from any thread)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            _OPEN_BUSES.discard(self)
            subs, queryables = list(self._subs), list(self._queryables)
            watches = list(self._watches)
        for item in (*subs, *queryables, *watches):
            item._close()
        try:
            self._session.close()
        except zenoh.ZError as err:
            log.warning("closing the zenoh session: %s", _one_line(err))
        for item in (*subs, *queryables):
            join = getattr(item, "_join", None)
            if join is not None:
                join(join_timeout_s)
        log.info("zenoh session closed")

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def install_signal_handlers(stop_event: threading.Event) -> None:
    """SIGINT/SIGTERM set ``stop_event`` (the service's main loop then closes the bus).

    A second signal while stopping restores the default action and re-raises it, so a
    stuck process can still be interrupted. Call from the main thread. Also starts
    :func:`watch_parent`: a child of the launcher stops the same way when the launcher dies.
    """

    def _handler(signum: int, _frame: object) -> None:
        if stop_event.is_set():
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        stop_event.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _handler)
    watch_parent(stop_event)


def watch_parent(stop_event: threading.Event, poll_s: float = PARENT_POLL_S) -> threading.Thread | None:
    """Set ``stop_event`` once the parent named by ``$COMDRIVE_PARENT_PID`` is gone.

    The launcher (`comdrive up`) sets the variable to its pid for every child. A launcher
    killed by SIGKILL cannot stop its children, and they do not notice by themselves: the
    peers stay connected to each other and a lockstep run would go on without anyone
    listening. When the parent dies the child is re-parented, ``os.getppid()`` changes, and
    this daemon thread sets the event within ``poll_s`` seconds (the main loop then closes
    the bus). Without the variable (a service started by hand) nothing is watched; returns
    the thread, or None.
    """
    value = os.environ.get(ENV_PARENT_PID)
    if not value:
        return None
    try:
        parent = int(value)
    except ValueError:
        log.warning("ignoring %s=%r: not a pid", ENV_PARENT_PID, value)
        return None

    def _watch() -> None:
        while not stop_event.is_set():
            now = os.getppid()
            if now != parent:
                log.warning("parent process %d is gone (parent now %d): stopping", parent, now)
                stop_event.set()
                return
            stop_event.wait(poll_s)

    thread = threading.Thread(target=_watch, name="comdrive-parent-watch", daemon=True)
    thread.start()
    return thread
