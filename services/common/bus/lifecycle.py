"""A service's life as a process: open the bus from the command line, run, stop on a signal
or when the launcher that started it is gone, close the bus (:func:`run_service`)."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading
from collections.abc import Callable
from typing import Any

from services.common.bus.config import BusError
from services.common.bus.session import Bus, open_session

log = logging.getLogger(__name__)

#: Environment variable the launcher sets for its children: its own pid. A service started
#: with it stops (as on SIGTERM) once its parent is no longer that process, so a launcher
#: killed with SIGKILL leaves no service running (see :func:`watch_parent`).
ENV_PARENT_PID = "COMDRIVE_PARENT_PID"

#: How often :func:`watch_parent` looks at the parent pid (seconds).
PARENT_POLL_S = 0.5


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
