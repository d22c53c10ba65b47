"""The publishers and subscribers a :class:`~services.common.bus.session.Bus` declares on its
zenoh session: typed publishers, subscribers (newest only, in order, with a callback, inline).
Create them through the bus, which closes them. Queryables live in
:mod:`~services.common.bus.queryable`, liveliness in :mod:`~services.common.bus.liveliness`.

Threading
---------
zenoh-python runs each callback in its own Python thread fed by zenoh. Our callbacks never
block and never call zenoh beyond reading the sample: they decode (bounded CPU work,
proportional to the payload), then append to an in-process buffer under a lock held for
O(1) work, and ring the subscription's doorbell (:class:`_Doorbell`). Everything slower
(user callbacks, queryable handlers, query replies) runs in a worker thread owned by this
module. The one exception is :class:`InlineSubscription`, whose short handler runs on the
callback thread itself, for a real-time path that should not pay a second thread hand-off.
The zenoh ``RingChannel`` / ``FifoChannel`` handlers are not used because their ``recv``
takes no timeout, which :meth:`Latest.wait` and :meth:`Queue.get` need; :class:`Latest` is
the same ring of one.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Generic, Protocol, TypeVar

import msgspec
import zenoh

from services.common import keyexprs
from services.common.bus.codec import (
    MIME, Codec, DecodeFailure, DropCounter, PayloadTooLarge, encode_checked, encoding_tag,
    payload_limit,
)
from services.common.bus.config import _one_line
from services.common.contract import SCHEMA_VERSION

log = logging.getLogger(__name__)

T = TypeVar("T", bound=msgspec.Struct)


class Bus(Protocol):
    """What an endpoint reads of the :class:`~services.common.bus.session.Bus` that declares it
    (a protocol, so that this module need not import the session, which imports it)."""

    vehicle: str
    _session: zenoh.Session

    @property
    def closed(self) -> bool: ...


def check_key(key_expr: str) -> str:
    if not isinstance(key_expr, str) or not key_expr.startswith(keyexprs.ROOT + "/"):
        raise ValueError(f"key {key_expr!r} is outside {keyexprs.ROOT}/ (build it with keyexprs)")
    return key_expr


def check_registry(key_expr: str, msg_type: type[msgspec.Struct]) -> None:
    topic = keyexprs.topic_for_key(key_expr)
    if topic is not None and topic.message is not msg_type:
        raise TypeError(
            f"{topic.name} carries {topic.message_type}, not {msg_type.__name__} "
            "(see services.common.keyexprs.TOPICS)"
        )


def _zenoh_encoding(msg_type: type[msgspec.Struct]) -> zenoh.Encoding:
    """:func:`~services.common.bus.codec.encoding_tag` of ``msg_type`` as zenoh's object."""
    return zenoh.Encoding(MIME).with_schema(f"{msg_type.__name__}/v{SCHEMA_VERSION}")


# ---------------------------------------------------------------------------- publishers
class Publisher(Generic[T]):
    """Publishes messages of one type on one key. Create with :meth:`Bus.publisher`."""

    def __init__(self, bus: Bus, key_expr: str, msg_type: type[T], block: bool) -> None:
        self.key = key_expr
        self.msg_type = msg_type
        self.tag = encoding_tag(msg_type)
        self.sent = 0
        self.refused = 0  # messages over the payload limit, not sent
        self._limit = payload_limit(msg_type)
        self._bus = bus
        self._failed_once = False
        self._refused_once = False
        self._zpub = bus._session.declare_publisher(
            key_expr,
            encoding=_zenoh_encoding(msg_type),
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
            payload = encode_checked(msg, self._limit)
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
class _Doorbell:
    """Wakes a subscription's readers: :meth:`ring` from the zenoh thread, :meth:`wait` in a reader.

    A held primitive lock is the "nothing new" state: ``ring`` releases it, ``wait`` acquires it.
    Both are single C calls, where a ``Condition``'s notify and wait run ~20 lines of Python each
    on every hop (docs/design/bus.md, "Threading inside a process").
    A ring with no reader waiting is kept until the next ``wait``, which then returns at once; the
    readers re-check their buffer in a loop, so a stale ring costs one loop, never a lost message.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._lock.acquire()

    def ring(self) -> None:
        try:
            self._lock.release()
        except RuntimeError:  # already rung and not yet taken
            pass

    def wait(self, timeout_s: float | None) -> None:
        if timeout_s is None:
            self._lock.acquire()
        elif timeout_s > 0:
            self._lock.acquire(timeout=timeout_s)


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
        self._encoding = _zenoh_encoding(msg_type)
        self._drops = DropCounter(f"{key_expr} [{msg_type.__name__}]")
        self._lock = threading.Lock()  # the buffer and the counters
        self._bell = _Doorbell()
        self._closed = False
        self._zsub = bus._session.declare_subscriber(key_expr, self._on_sample)

    # Runs on a zenoh callback thread: must not block and must not call zenoh.
    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Each attribute read of a sample builds a Python object in zenoh's binding (a few us on a
        # cold core): the payload is read once, and the encoding compared as zenoh's own object;
        # only a sample that fails that comparison has its encoding turned into text.
        try:
            payload = sample.payload
            size = len(payload)
            # A DELETE carries no payload: its kind is only looked up then, reading it being dear
            # (docs/design/bus.md, "Threading inside a process")
            if not size and sample.kind != zenoh.SampleKind.PUT:
                raise DecodeFailure("delete", "DELETE sample")
            if size > self._codec.max_bytes:  # before copying it out of zenoh
                raise DecodeFailure("oversize", f"{size} bytes, over the {self._codec.max_bytes} bytes "
                                                f"of a {self.msg_type.__name__}")
            encoding = sample.encoding
            if encoding == self._encoding:
                msg = self._codec.decode_tagged(payload.to_bytes())
            else:
                msg = self._codec.decode(payload.to_bytes(), str(encoding))
        except DecodeFailure as failure:
            with self._lock:
                self.received += 1
            self._drops.count(failure.kind, failure.detail)
            return
        except Exception as err:  # noqa: BLE001 - nothing may escape into zenoh
            with self._lock:
                self.received += 1
            self._drops.count("error", repr(err))
            return
        self._accept(msg)

    def _accept(self, msg: T) -> None:
        """Hand a decoded message to the readers (on the zenoh callback thread)."""
        with self._lock:
            self.received += 1
            self.accepted += 1
            evicted = self._deliver(msg)
        self._bell.ring()
        if evicted:
            self._drops.count("overflow", "queue full, oldest message evicted")

    def _deliver(self, msg: T) -> bool:
        """Store ``msg`` (called with the lock held); True if an older message was evicted."""
        raise NotImplementedError

    def _take(self) -> tuple[bool, T | None]:
        """(found, message): the next message for a reader (called with the lock held)."""
        raise NotImplementedError

    def _next(self, timeout_s: float | None) -> T | None:
        """The next message, waiting up to ``timeout_s`` s (None: until one arrives or the
        subscription closes); None on timeout or once closed."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            with self._lock:
                found, msg = self._take()
                more = found and self._has_more()
                closed = self._closed
            if found or closed:
                if more or closed:
                    self._bell.ring()  # pass it on: another reader, or this one's next call
                return msg
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                return None
            self._bell.wait(remaining)

    def _has_more(self) -> bool:
        return False

    @property
    def dropped(self) -> dict[str, int]:
        """Dropped samples by kind (see :data:`DROP_KINDS`)."""
        return self._drops.counts

    def _close(self) -> None:
        with self._lock:
            self._closed = True
        self._bell.ring()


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

    def _take(self) -> tuple[bool, T | None]:
        if not self._fresh:
            return False, None
        self._fresh = False
        return True, self._value

    def get(self) -> T | None:
        """The newest message not yet returned by get/wait, or None (never blocks)."""
        with self._lock:
            return self._take()[1]

    def wait(self, timeout_s: float | None = None) -> T | None:
        """Like :meth:`get`, but wait up to ``timeout_s`` seconds for a new message."""
        return self._next(timeout_s)

    def peek(self) -> T | None:
        """The newest message ever received (returned or not), or None."""
        with self._lock:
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

    def _take(self) -> tuple[bool, T | None]:
        if not self._items:
            return False, None
        return True, self._items.popleft()

    def _has_more(self) -> bool:
        return bool(self._items)

    def get(self, timeout_s: float | None = 0.0) -> T | None:
        """The oldest queued message; waits up to ``timeout_s`` s (None: until one or close)."""
        return self._next(timeout_s)

    def drain(self) -> list[T]:
        """Every queued message, oldest first, without waiting."""
        with self._lock:
            items = list(self._items)
            self._items.clear()
            return items

    def __len__(self) -> int:
        with self._lock:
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
            msg = self._next(None)
            if msg is None:  # closed
                return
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


class InlineSubscription(Subscription[T]):
    """Calls ``handler(msg)`` on the subscription's zenoh callback thread, as each message is
    decoded: no hand-off to a thread of ours, for a real-time path whose handler is short
    (the planner's real-time control answer: docs/design/bus.md, "Threading inside a process").

    The thread is zenoh-python's Python thread for this subscription (not zenoh's network
    thread): while the handler runs, this subscription's next samples wait in zenoh's channel,
    in order, and nothing else is held up. So the handler must be fast next to the message
    period, and must not wait on anything that waits on this subscription. An exception it
    raises is logged (the first) and counted in ``handler_errors``; the next message is still
    delivered. Counters as for every subscription; nothing is buffered, so there is no overflow.
    """

    def __init__(self, bus: Bus, key_expr: str, msg_type: type[T], handler: Callable[[T], Any]) -> None:
        self.handler = handler
        self.handler_errors = 0
        super().__init__(bus, key_expr, msg_type)

    def _accept(self, msg: T) -> None:
        with self._lock:
            self.received += 1
            self.accepted += 1
            if self._closed:  # a sample in flight as the bus closes
                return
        try:
            self.handler(msg)
        except Exception:  # noqa: BLE001 - nothing may escape into zenoh
            self.handler_errors += 1
            if self.handler_errors == 1:
                log.exception("inline handler for %s raised; later errors are only counted", self.key)
