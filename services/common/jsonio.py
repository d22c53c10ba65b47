"""JSON reports as valid JSON, written atomically.

Python's ``json`` writes a float NaN or infinity as a bare ``NaN`` / ``Infinity``, which is not
JSON (strict parsers, ``jq`` and browsers refuse the file). Every report this project writes
goes through :func:`dumps`: a missing figure is ``null``. :func:`write_atomic` writes to a
temporary file beside the target and renames it over the target, so a reader (or a run
interrupted mid-write) sees the old file or the new one, never half of one.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any


def finite_or_none(value: Any) -> Any:
    """``value`` with every non-finite float (NaN, ±inf) replaced by ``None``, recursively
    through dicts, lists and tuples; numpy scalars become Python numbers."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_none(v) for v in value]
    item = getattr(value, "item", None)  # numpy scalar (or 0-d array)
    if callable(item) and getattr(value, "shape", None) == ():
        return finite_or_none(item())
    tolist = getattr(value, "tolist", None)  # numpy array
    if callable(tolist) and hasattr(value, "shape"):
        return finite_or_none(tolist())
    return value


def dumps(data: Any, indent: int | None = 2) -> str:
    """``data`` as strict JSON text (NaN and infinities as ``null``)."""
    return json.dumps(finite_or_none(data), indent=indent, allow_nan=False)


def write_atomic(path: Path | str, data: Any, indent: int | None = 2) -> Path:
    """Write ``data`` as strict JSON to ``path`` atomically (temporary file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = dumps(data, indent) + "\n"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path
