"""glibc's allocator settings: large arrays mapped (the simulator node), or kept (learned).

**Large blocks mapped** (:func:`map_large_blocks`, the simulator node). A rollout that returns
every frame allocates arrays of several MB (16 Contain designs, 150 frames: 4.9 MB) and frees
them. glibc raises its mmap threshold each time such a mapped block is freed (up to 32 MB),
so from the second rollout on they come from the heap, and the freed heap fragments: the
process keeps it. Measured in one process (`bench/memory_soak.py --return-frames`, 80
rollouts of 16 designs): RSS +262 kB a rollout with malloc's bytes in use flat, and +0.13 kB
a rollout (and 50 MB less RSS) with the threshold fixed at 1 MiB, which is what a goal of the
simulator node publishing its states grew by per batch. A fixed threshold stops the
adjustment: every block of 1 MiB or more is mapped and given back when freed.

**Freed memory kept** (the learned simulator, opt-in).

A learned step allocates and frees tens of tensors of 1-10 MB (edge latents, ``E x 32``),
and their sizes change from step to step with the number of edges. With glibc's defaults a
request above the (dynamic) mmap threshold is mapped anew, and the top of the heap is given
back to the kernel as soon as more than twice the threshold is free there, which is what
happens at the end of every step; the next step faults the same memory in again, one fault
per 4 KiB page. Measured on a full forward rollout of 16 Contain designs
(docs/decisions/gns-reverse-sweep.md): with one weights file (training leg 6) 0.3-1.7 million
minor page faults and 2-3 s of system time per rollout with the defaults, 18-27 thousand with
the thresholds below, and a 1.24x faster rollout; with the next one (leg 7, fewer edges) the
defaults fault only 2-580 thousand pages and the setting made the rollout 0.8-0.9x as fast
(more user time). Opt-in, therefore: ``LearnedSimulator(retain_memory=True)``.

:func:`retain_freed_memory` sets ``M_MMAP_THRESHOLD`` (requests below it come from the
heap) and ``M_TRIM_THRESHOLD`` (free memory kept at the top of the heap before it is given
back) with ``mallopt(3)``. The settings are process-wide. Nothing changes on a C library
without ``mallopt``, when the operator has set glibc's own allocator environment
(``MALLOC_TRIM_THRESHOLD_``, ``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TOP_PAD_``,
``GLIBC_TUNABLES``), or when ``DIFFDESIGN_RETAIN_MEMORY=0``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
OPERATOR_ENV = ('MALLOC_TRIM_THRESHOLD_', 'MALLOC_MMAP_THRESHOLD_', 'MALLOC_TOP_PAD_',
                'GLIBC_TUNABLES')
OPT_OUT_ENV = 'DIFFDESIGN_RETAIN_MEMORY'
_applied: tuple[int, int] | None = None
_mapped: int | None = None


def _left_to_the_operator() -> bool:
    """Whether glibc's allocator environment or the opt-out says to change nothing."""
    return os.environ.get(OPT_OUT_ENV, '1') == '0' or any(k in os.environ for k in OPERATOR_ENV)


def _mallopt():
    try:
        fn = ctypes.CDLL(ctypes.util.find_library('c')).mallopt
    except (OSError, AttributeError, TypeError):
        return None
    fn.argtypes = (ctypes.c_int, ctypes.c_int)
    return fn


def map_large_blocks(mmap_mb: int = 1) -> bool:
    """Fix glibc's mmap threshold at ``mmap_mb`` MiB; return whether it is in effect.

    Idempotent and process-wide. Blocks of that size or more are mapped and returned to the
    kernel when freed, so repeated large temporary arrays do not fragment the heap. Changes
    nothing where the operator set glibc's allocator environment, with
    ``DIFFDESIGN_RETAIN_MEMORY=0``, or without ``mallopt``.
    """
    global _mapped  # noqa: PLW0603 - one setting per process, as mallopt's
    if not 1 <= mmap_mb < 2048:
        raise ValueError(f'mmap threshold must be in [1, 2048) MiB, got {mmap_mb}')
    if _left_to_the_operator():
        return False
    if _mapped == mmap_mb:
        return True
    mallopt = _mallopt()
    if mallopt is None or mallopt(M_MMAP_THRESHOLD, mmap_mb << 20) != 1:
        return False
    _mapped = mmap_mb
    return True


def retain_freed_memory(trim_mb: int = 512, mmap_mb: int = 64) -> bool:
    """Set glibc's trim and mmap thresholds (MiB); return whether they are in effect.

    Idempotent. A process keeps up to ``trim_mb`` of freed heap (per malloc arena) for reuse
    instead of faulting it in again; requests of ``mmap_mb`` or more are still mapped on
    demand. Returns False, changing nothing, where the module docstring says so.
    """
    global _applied  # noqa: PLW0603 - one setting per process, as mallopt's
    if not (1 <= trim_mb < 2048 and 1 <= mmap_mb < 2048):
        raise ValueError(f'thresholds must be in [1, 2048) MiB, got trim {trim_mb}, '
                         f'mmap {mmap_mb}')
    if _left_to_the_operator():
        return False
    if _applied == (trim_mb, mmap_mb):
        return True
    mallopt = _mallopt()
    if mallopt is None:
        return False
    ok_mmap = mallopt(M_MMAP_THRESHOLD, mmap_mb << 20) == 1
    ok_trim = mallopt(M_TRIM_THRESHOLD, trim_mb << 20) == 1
    if ok_mmap and ok_trim:
        _applied = (trim_mb, mmap_mb)
    return ok_mmap and ok_trim
