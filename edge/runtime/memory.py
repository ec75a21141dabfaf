"""The daemon's memory, touched before the loop: no first-touch page faults inside a step.

SLAM's map grows by doubling up to `max_landmarks`, and a resample at a full map writes ~14 MB
(100 particles). Memory the process has never touched costs a page fault per 4 KiB on its
first write: in the project's VM 13.6 ms for 14 MB against 0.7 ms for memory already touched,
so the frame that grew the map to its cap took 45 ms in `bench/fuzz.py` (docs/results/reliability.md).
The usual real-time remedy on Linux: keep the C heap's memory once touched (glibc's `mallopt`:
no trimming, no separate mmap per large block, one arena for every thread) and touch what the
run will need at start-up. One arena: glibc gives a thread that allocates its own arena (a fresh
mmap'd heap the touch never reached), so the daemon's loop and SLAM's worker grew new memory
while the touched main heap sat free; with one, a 0.3 h soak's RSS growth after lap 1 fell from
5.9 % to 2.1 % (docs/results/reliability.md).

`prefault_heap(nbytes)` does that where the C library is glibc; elsewhere it does nothing and
says so. The daemon calls it before its warm-up with `slam_bytes` of its SLAM settings.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

M_TRIM_THRESHOLD = -1  # glibc mallopt parameters (malloc.h)
M_MMAP_MAX = -4
M_ARENA_MAX = -8
LANDMARK_BYTES = 2 * 8 + 4 * 8 + 1 + 4 + 8 + 1 + 8 + 8  # FastSlam MAP_FIELDS, per particle and slot


def slam_bytes(particles: int, max_landmarks: int) -> int:
    """What FastSLAM's map may hold at once at its cap: the live set, the resample's second set and
    the set a growth copies from, plus 16 MiB for everything else the step allocates."""
    return 3 * particles * max_landmarks * LANDMARK_BYTES + (16 << 20)


def prefault_heap(nbytes: int) -> bool:
    """Keep freed heap memory in the process and touch `nbytes` of it now. Returns False (doing
    nothing) where the C library is not glibc."""
    if nbytes <= 0 or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False  # musl and others: no mallopt
    if not (mallopt(M_MMAP_MAX, 0) and mallopt(M_TRIM_THRESHOLD, -1) and mallopt(M_ARENA_MAX, 1)):
        return False
    import numpy as np

    block = np.empty(nbytes // 8)
    block[:] = 0.0  # the first write is what faults the pages in
    del block  # back to the heap, which now keeps it
    return True
