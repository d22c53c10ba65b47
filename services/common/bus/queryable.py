"""Queryables a :class:`~services.common.bus.session.Bus` declares: a key answered by a handler
that runs on a worker thread owned by this module, never on zenoh's callback thread
(docs/design/bus.md, "Threading inside a process"). Create them through the bus, which closes them.
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable

import msgspec
import zenoh

from services.common import keyexprs
from services.common.bus.codec import DropCounter, PayloadTooLarge, encode_checked, encoding_tag
from services.common.bus.config import _one_line
from services.common.bus.endpoints import Bus

log = logging.getLogger(__name__)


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
        if self._topic is not None and type(msg) is not self._topic.message:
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
