"""Names of a recording's segment files (no rerun import: the launcher and benches use it).

A long recording is written as ``recording.rrd``, ``recording.1.rrd``, ``recording.2.rrd``, …
(see ``Recorder.maybe_rotate``); all share one recording id, so ``rerun recording*.rrd`` shows
one recording.
"""

from __future__ import annotations

from pathlib import Path

#: Seconds a closing viz gives rerun's ``rrd optimize`` to end one recording file with its index
#: (``recording.add_index``; docs/design/bus.md, "The recorder's memory"); past it the file
#: stays valid but without the index. The launcher waits this long for the viz to stop.
INDEX_AT_CLOSE_TIMEOUT_S = 60.0


def segment_path(first: Path, index: int) -> Path:
    """Segment ``index`` of a recording whose first file is ``first``: ``recording.3.rrd``."""
    first = Path(first)
    return first if index == 0 else first.with_name(f"{first.stem}.{index}{first.suffix}")


def segment_files(first: Path) -> list[Path]:
    """Every existing segment of the recording that starts at ``first``, in order."""
    out: list[Path] = []
    while segment_path(first, len(out)).exists():
        out.append(segment_path(first, len(out)))
    return out
