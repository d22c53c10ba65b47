"""Where a result comes from, recorded beside it: the command line, the commit and the machine.

``comdrive bench`` and ``comdrive eval --out`` write these into their JSON; ``comdrive report``
reads them back (``services/report/provenance.py``) and prints them under each table.
"""

from __future__ import annotations

import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path


def machine() -> dict:
    """CPU count, platform, Python and the load average now (call it at the start of the run)."""
    return {"cpu_count": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
            "load_average_at_start": list(os.getloadavg())}


def commit() -> str:
    """``git describe --always --dirty`` of this checkout; "unknown" outside a git checkout."""
    try:
        return subprocess.run(["git", "describe", "--always", "--dirty"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def record(argv: list[str] | None = None) -> dict:
    """``{"machine", "command", "commit"}`` of this run; the command is ``comdrive`` and ``argv``
    (default: this process's arguments), quoted for a shell so that it runs again as written (a
    regime such as ``oracle://#in a hurry`` keeps its spaces)."""
    args = sys.argv[1:] if argv is None else argv
    return {"machine": machine(), "command": shlex.join(["comdrive", *args]), "commit": commit()}
