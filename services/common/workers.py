"""Worker processes that end with the process that started them.

A process pool's workers (``concurrent.futures.ProcessPoolExecutor``) outlive a parent that is
killed (``kill PID``, SIGKILL, the OOM killer): they go on with the episodes already queued to
them, on every core, for minutes, beside whatever the user starts next. :func:`exit_with_parent`,
called in each worker's initializer, ends a worker within ``poll_s`` of its parent's death.
"""

from __future__ import annotations

import os
import threading
import time

#: How often a worker checks that its parent is still there (s).
POLL_S = 0.5


def exit_with_parent(parent: int | None = None, poll_s: float = POLL_S) -> None:
    """In a worker process: exit (status 1, no clean-up: the parent that wanted the results is
    gone) as soon as the process that started it has died. A daemon thread polls the parent pid;
    an orphan is handed to another parent (init or a subreaper), which is what it watches for.

    ``parent``: the pid of the process that started the pool (``initargs=(os.getpid(),)``). Without
    it a worker whose parent died while it was still starting would take init for its parent and
    never notice; with it, such a worker exits at once."""
    parent = os.getppid() if parent is None else parent
    if os.getppid() != parent:
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()
