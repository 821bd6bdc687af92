"""Keep freed memory in the process: glibc's allocator settings for the learned simulator.

A learned step allocates and frees tens of tensors of 1-10 MB (edge latents, ``E x 32``).
glibc serves a request of at least its mmap threshold with a fresh ``mmap`` and returns it
on free; the threshold then rises to the freed size, so the next request of the same size
is again at least the threshold and is mapped anew. Every such tensor costs a page fault
per 4 KiB page, and the top of the heap is given back to the kernel as soon as 2x the
threshold is free. Measured on a full forward rollout of 16 Contain designs
(BENCHMARKS.md, "Forward + backward by a reverse sweep"): 1.5-1.7 million minor page faults
and 2-3 s of system time per rollout with glibc's defaults, about 1,000 faults and 0.05 s
with the thresholds below, at the same peak resident memory.

:func:`retain_freed_memory` sets ``M_MMAP_THRESHOLD`` (requests below it come from the
heap) and ``M_TRIM_THRESHOLD`` (free memory kept at the top of the heap before it is given
back) with ``mallopt(3)``. The settings are process-wide; on a C library without
``mallopt`` (not glibc) nothing changes.
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
_applied: tuple[int, int] | None = None


def retain_freed_memory(trim_mb: int = 512, mmap_mb: int = 64) -> bool:
    """Set glibc's trim and mmap thresholds (MiB); return whether they are in effect.

    Idempotent. A process keeps up to ``trim_mb`` of freed heap for reuse instead of
    faulting it in again; requests of ``mmap_mb`` or more are still mapped on demand.
    """
    global _applied  # noqa: PLW0603 - one setting per process, as mallopt's
    if trim_mb < 1 or mmap_mb < 1:
        raise ValueError(f'thresholds must be >= 1 MiB, got trim {trim_mb}, mmap {mmap_mb}')
    if _applied == (trim_mb, mmap_mb):
        return True
    name = ctypes.util.find_library('c')
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    ok = (mallopt(M_MMAP_THRESHOLD, mmap_mb << 20) == 1
          and mallopt(M_TRIM_THRESHOLD, trim_mb << 20) == 1)
    if ok:
        _applied = (trim_mb, mmap_mb)
    return ok
