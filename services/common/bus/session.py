"""The bus: a zenoh session with typed helpers (:class:`Bus`), opened by :func:`open_session`.

Never fork a process after :func:`open_session`; start other processes with ``subprocess``.
"""

from __future__ import annotations

import atexit
import collections
import logging
import threading
from collections.abc import Callable, Iterable
from typing import Any, TypeVar

import msgspec
import zenoh

from services.common import keyexprs
from services.common.keyexprs import Topic
from services.common.bus.codec import Codec, DecodeFailure, DropCounter
from services.common.bus.config import BusConfig, BusError, _one_line
from services.common.bus.endpoints import (
    CallbackSubscription, InlineSubscription, Latest, Publisher, Queue, Subscription, check_key,
    check_registry,
)
from services.common.bus.liveliness import AliveToken, AliveWatch
from services.common.bus.queryable import Queryable

log = logging.getLogger(__name__)

T = TypeVar("T", bound=msgspec.Struct)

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

    def _route(self, topic: Topic | str, msg_type: type[T] | None) -> tuple[str, type[T]]:
        """(key, message class) of a registered ``topic`` for this vehicle, or of a raw key with
        the ``msg_type`` it carries (keys outside the registry: tools and tests)."""
        self._check_open()
        if isinstance(topic, Topic):
            if msg_type is not None:
                raise TypeError(f"{topic.name} carries {topic.message_type}: pass the topic alone")
            return topic.key(self.vehicle), topic.message
        check_key(topic)
        if msg_type is None:
            raise TypeError(f"key {topic!r}: pass msg_type, or the registry's Topic")
        check_registry(topic, msg_type)
        return topic, msg_type

    # -- pub/sub
    def publisher(
        self, topic: Topic | str, *, msg_type: type[T] | None = None, block: bool | None = None
    ) -> Publisher[T]:
        """Typed publisher of ``topic`` (or of a raw key carrying ``msg_type``). ``block``:
        congestion control BLOCK (default: the registry's ``event`` flag, DROP for periodic state
        topics)."""
        key_expr, msg_type = self._route(topic, msg_type)
        if block is None:
            entry = keyexprs.topic_for_key(key_expr)
            block = bool(entry and entry.event)
        return Publisher(self, key_expr, msg_type, block)

    def latest(self, topic: Topic | str, *, msg_type: type[T] | None = None) -> Latest[T]:
        """Subscriber keeping only the newest message (ring of one)."""
        key_expr, msg_type = self._route(topic, msg_type)
        return self._register("_subs", Latest(self, key_expr, msg_type))

    def queue(self, topic: Topic | str, maxsize: int = 64, *, msg_type: type[T] | None = None) -> Queue[T]:
        """Subscriber handing every message over in order (up to ``maxsize`` buffered)."""
        key_expr, msg_type = self._route(topic, msg_type)
        return self._register("_subs", Queue(self, key_expr, msg_type, maxsize))

    def subscribe(
        self, topic: Topic | str, callback: Callable[[T], Any], maxsize: int = 64, *,
        msg_type: type[T] | None = None,
    ) -> CallbackSubscription[T]:
        """Subscriber calling ``callback(msg)`` on a worker thread (never on zenoh's)."""
        key_expr, msg_type = self._route(topic, msg_type)
        return self._register(
            "_subs", CallbackSubscription(self, key_expr, msg_type, callback, maxsize)
        )

    def inline(self, topic: Topic | str, handler: Callable[[T], Any], *,
               msg_type: type[T] | None = None) -> InlineSubscription[T]:
        """Subscriber calling ``handler(msg)`` on zenoh's callback thread for this subscription,
        with no hand-off: only for a short handler on a real-time path (see
        :class:`~services.common.bus.endpoints.InlineSubscription`)."""
        key_expr, msg_type = self._route(topic, msg_type)
        return self._register("_subs", InlineSubscription(self, key_expr, msg_type, handler))

    def put_raw(self, key_expr: str, payload: bytes, encoding: str) -> None:
        """Publish bytes as they are, with any encoding string (tools and tests only)."""
        self._check_open()
        self._session.put(
            key_expr, payload, encoding=encoding,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    # -- queries
    def queryable(
        self, topic: Topic | str, handler: Callable[[], msgspec.Struct | None]
    ) -> Queryable:
        """Answer queries on ``topic`` (or a raw key) with ``handler()`` (run on a worker thread)."""
        self._check_open()
        key_expr = topic.key(self.vehicle) if isinstance(topic, Topic) else check_key(topic)
        return self._register("_queryables", Queryable(self, key_expr, handler))

    def query(self, topic: Topic | str, timeout_s: float = 1.0, *,
              msg_type: type[T] | None = None) -> T | None:
        """Ask the queryable(s) on ``topic`` (or a raw key carrying ``msg_type``); the first valid
        reply, or None.

        Blocks the caller up to ``timeout_s`` seconds; never call it from a zenoh callback.
        """
        if isinstance(topic, Topic):
            key_expr, msg_type = self._route(topic, msg_type)
        else:  # a raw key: any type may be asked for (a reply of another type is dropped)
            self._check_open()
            key_expr = check_key(topic)
            if msg_type is None:
                raise TypeError(f"key {topic!r}: pass msg_type, or the registry's Topic")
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
