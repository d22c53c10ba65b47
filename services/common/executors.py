"""Where a command's independent jobs (episodes, labelled samples) run: ``--executor local`` (this
process, or a process pool with ``--workers``) or ``--executor ray`` (Ray tasks).

:class:`RayExecutor` is a :class:`concurrent.futures.Executor`: ``submit`` starts a Ray task and
returns its future (``ObjectRef.future()``), so a caller written for a process pool (``submit`` and
``as_completed``, or ``map``) runs unchanged on a Ray cluster, and assembles its report in the
same order. Ray is an optional extra (``pip install -e '.[cluster]'``); nothing imports it until a
command asks for ``--executor ray``. How to start a cluster and how the checkpoint and prompts
reach its workers: docs/design/evaluation.md, "Ray: when one machine is not enough".
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import socket
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future
from pathlib import Path

log = logging.getLogger(__name__)

EXECUTORS = ("local", "ray")
RAY_MISSING = "--executor ray needs Ray, an optional extra: pip install -e '.[cluster]'"
#: The checkout a driver ships to a remote cluster's workers (its code, checkpoint and prompts),
#: when it is one (an installed package is not: its workers must have the project installed).
CHECKOUT = Path(__file__).resolve().parents[2]
#: How long a cluster address may take to accept a connection (s).
CONNECT_TIMEOUT_S = 5.0
#: Ray's setting of its workers' niceness, relative to the raylet's.
NICENESS_ENV = "RAY_worker_niceness"


class ExecutorError(ValueError):
    """Ray missing, or its cluster not reachable; one line."""


def add_executor_arguments(parser: argparse.ArgumentParser, prefix: str = "", workers: bool = True) -> None:
    """``--executor {local,ray}`` and ``--ray-address ADDR``; ``prefix`` starts their help (e.g.
    ``"style-authority: "`` on a parser shared by several commands); ``workers``: whether the
    command has ``--workers`` (the local pool's processes, a local Ray's CPUs)."""
    where = ("local (this process, or --workers processes) or ray (Ray tasks; a local Ray of --workers CPUs, "
             "every core when --workers is 1, unless --ray-address)" if workers else
             "local (this process) or ray (Ray tasks; a local Ray of every core, unless --ray-address)")
    parser.add_argument("--executor", choices=EXECUTORS, default="local",
                        help=f"{prefix}where the jobs run: {where}")
    parser.add_argument("--ray-address", metavar="ADDR", default=None,
                        help=f"{prefix}with --executor ray: join this Ray cluster ('auto': the one `ray start` "
                             "began on this machine) instead of starting a local one")


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ExecutorError(RAY_MISSING) from None
    return ray


#: Per worker process: whether the initializer of :func:`_call` has run.
_INITIALISED: set[Callable[[], None]] = set()


def _call(initializer: Callable[[], None] | None, fn: Callable, args: tuple, kwargs: dict):
    """The body of every Ray task: ``initializer`` once per worker process (as a process pool's
    initializer runs), then ``fn(*args, **kwargs)``."""
    if initializer is not None and initializer not in _INITIALISED:
        initializer()
        _INITIALISED.add(initializer)
    return fn(*args, **kwargs)


@contextlib.contextmanager
def _worker_niceness_of_the_driver():
    """A local Ray's workers at the driver's priority, as a process pool's are. Ray starts its
    workers 15 nicer than its daemons (``RAY_worker_niceness``), so on a machine busy with other
    work its episodes got the cores last and ran slower than the pool's (docs/design/evaluation.md,
    "Ray: when one machine is not enough"). A value the user exported stays; the raylet reads it
    once, at start."""
    before = os.environ.get(NICENESS_ENV)
    os.environ.setdefault(NICENESS_ENV, "0")
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(NICENESS_ENV, None)


def _check_reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Fail in one line when nothing listens at a ``HOST:PORT`` address: Ray itself waits for an
    absent cluster for minutes. ``auto`` and ``local`` are Ray's to resolve."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise ExecutorError(f"--ray-address {address}: no Ray cluster answers there ({exc})") from None


def _one_line(address: str | None, exc: BaseException) -> str:
    """Ray's refusal to start or join, with its cause (a cluster with token authentication refuses
    a driver without ``RAY_AUTH_MODE=token`` and the token)."""
    why = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    cause = exc.__cause__
    if cause is not None and str(cause).strip():
        why += f" ({str(cause).strip().splitlines()[0][:200]})"
    return f"--ray-address {address}: {why}" if address else f"a local Ray: {why}"


class RayExecutor(Executor):
    """Each ``submit`` one Ray task of one CPU; ``initializer`` runs once in each worker process
    before its first task (e.g. one torch thread, as in a process pool's workers).

    ``address`` None: a local Ray of ``num_cpus`` CPUs (every core if None), no dashboard, started
    here and stopped by :meth:`shutdown`. An address joins that cluster and gives it this checkout
    as its ``working_dir``, so every node's workers run this code on this checkpoint and these
    prompts. A Ray this process has already joined is used as it is and left running."""

    def __init__(self, address: str | None = None, num_cpus: int | None = None,
                 initializer: Callable[[], None] | None = None) -> None:
        ray = _import_ray()
        self._ray = ray
        self._initializer = initializer
        self._owned = not ray.is_initialized()
        self._pending: set = set()
        t0 = time.perf_counter()
        if self._owned:
            if address is not None:
                _check_reachable(address)
            try:
                if address is None:
                    # "local": a Ray of its own, never one that another command started on this machine
                    with _worker_niceness_of_the_driver():
                        ray.init(address="local", num_cpus=num_cpus or os.cpu_count(), include_dashboard=False,
                                 logging_level=logging.WARNING)
                else:
                    ray.init(address=address, runtime_env=self._runtime_env(address),
                             logging_level=logging.WARNING)
            except (ConnectionError, ValueError, RuntimeError) as exc:
                raise ExecutorError(_one_line(address, exc)) from None
        self._task = ray.remote(num_cpus=1)(_call)
        joined = "the Ray already joined" if not self._owned else address or "a local Ray"
        log.info("ray: %s (%g CPUs) in %.1f s", joined, ray.cluster_resources().get("CPU", 0),
                 time.perf_counter() - t0)

    @staticmethod
    def _runtime_env(address: str) -> dict | None:
        """This checkout as the workers' ``working_dir`` on a cluster, whose nodes may hold other
        code (Ray leaves out what .gitignore names: .venv, data/, runs/; and .git, here)."""
        if address == "local" or not (CHECKOUT / "pyproject.toml").is_file():
            return None  # a new Ray on this machine sees this checkout; an installed package ships nothing
        return {"working_dir": str(CHECKOUT), "excludes": [".git"]}

    def submit(self, fn: Callable, /, *args, **kwargs) -> Future:
        ref = self._task.remote(self._initializer, fn, args, kwargs)
        self._pending.add(ref)
        future = ref.future()
        future.add_done_callback(lambda _f, r=ref: self._pending.discard(r))
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Cancel the tasks not done when ``cancel_futures``; stop (or leave) the Ray this
        executor started (or joined)."""
        if cancel_futures:
            for ref in list(self._pending):
                self._ray.cancel(ref)
        if self._owned and self._ray.is_initialized():
            self._ray.shutdown()


def open_executor(executor: str, workers: int, ray_address: str | None,
                  local: Callable[[int], Executor], initializer: Callable[[], None] | None = None
                  ) -> Executor | None:
    """The executor of ``--executor``: ``local(workers)`` for local when ``workers`` > 1 (None: run
    in this process), else a :class:`RayExecutor` (a local Ray of ``workers`` CPUs when it is > 1)."""
    if executor not in EXECUTORS:
        raise ExecutorError(f"--executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if ray_address is not None and executor != "ray":
        raise ExecutorError("--ray-address needs --executor ray")
    if executor == "local":
        return local(workers) if workers > 1 else None
    return RayExecutor(ray_address, workers if workers > 1 else None, initializer)
