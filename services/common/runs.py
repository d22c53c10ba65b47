"""Run directories: ``runs/<YYYYmmdd-HHMMSS>[-N]/``, one per run, never shared.

Two runs started in the same second get ``…-120301/`` and ``…-120301-2/``: the directory is
claimed with an exclusive ``mkdir``, so two processes racing for a name cannot both get it.
"""

from __future__ import annotations

import time
from pathlib import Path


def new_run_dir(root: Path | str = "runs", now: float | None = None) -> Path:
    """Create and return a directory under ``root`` that no other run uses."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now))
    for n in range(1, 10_000):
        path = root / (stamp if n == 1 else f"{stamp}-{n}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise RuntimeError(f"no free run directory for {stamp} under {root}")
