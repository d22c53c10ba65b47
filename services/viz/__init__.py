"""Viz service: records the bus traffic into a rerun recording (file and/or live viewer).

rerun's native side allocates through mimalloc, which keeps the pages it frees resident until a
delayed purge (``purge_delay``, 1 s by default in rerun 0.41's mimalloc 3.1) that in the
recorder did not come: of a 180 MB burst of logged rows, 178 MB were still resident 2 s after
the flush (55 MB with the purge at once). Each chunk batch (``recording.BATCH_FLUSH_S`` of
logged rows, ~1 kB a row until it is cut) left its high-water mark behind, so the viz's RSS
climbed in steps with every slower batch, ~9 % in a 10-minute soak.
:data:`MIMALLOC_PURGE_DELAY` ``0`` hands freed pages back at once. mimalloc reads it when
rerun's native library loads, so it is set here, before any module of this package imports
rerun; a value already in the environment is kept.
"""

import os

#: mimalloc's purge delay (ms) for rerun's allocator in this process and the ones it starts.
MIMALLOC_PURGE_DELAY = "0"

os.environ.setdefault("MIMALLOC_PURGE_DELAY", MIMALLOC_PURGE_DELAY)
