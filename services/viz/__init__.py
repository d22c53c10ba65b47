"""Viz service: records the bus traffic into a rerun recording (file and/or live viewer).

rerun's native side allocates through mimalloc, which keeps the pages it frees resident until a
delayed purge that in the recorder did not come, so each chunk batch left its high-water mark
behind and the viz's memory climbed in steps (docs/design/bus.md, "The recorder's memory").
:data:`MIMALLOC_PURGE_DELAY` ``0`` hands freed pages back at once. mimalloc reads it when
rerun's native library loads, so it is set here, before any module of this package imports
rerun; a value already in the environment is kept.
"""

import os

#: mimalloc's purge delay (ms) for rerun's allocator in this process and the ones it starts.
MIMALLOC_PURGE_DELAY = "0"

os.environ.setdefault("MIMALLOC_PURGE_DELAY", MIMALLOC_PURGE_DELAY)
