"""Liveliness on the bus: the token a running service declares and the watch that sees the
services of a vehicle appear and go away. Create them through the
:class:`~services.common.bus.session.Bus`, which closes them.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
from collections.abc import Iterable

import zenoh

from services.common import keyexprs
from services.common.bus.endpoints import Bus

log = logging.getLogger(__name__)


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
