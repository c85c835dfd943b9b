"""The process's memory allocator, tuned for training on a CPU.

A training step of the demo's fusion allocates and frees a dozen tensors of 38 MB (18 class
scores for half a million voxels). glibc's ``malloc`` maps every block above 32 MB fresh
from the kernel and unmaps it when freed, so each such tensor pays one page fault per 4 KiB
on first touch, every step. :func:`keep_freed_memory` serves large blocks from the heap
instead and keeps freed memory with the process (measured on the demo's fusion step, one
thread: 523 ms -> 445 ms; the tokenizer and predictor steps, whose tensors are small, do not
change). ``fsfnet train`` and ``fsfnet demo`` apply it when they train on the CPU. The cost: a
heap gives memory back from its top only, so a process that once held large tensors may keep
more resident memory than it uses (up to the tensors' peak).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
_M_MMAP_MAX = -4
KEPT_BYTES = 1 << 30  # free memory the heap keeps before it returns any to the kernel


def keep_freed_memory() -> bool:
    """On Linux with glibc: no block is mapped on its own (``M_MMAP_MAX`` 0) and up to
    :data:`KEPT_BYTES` of freed heap stay with the process (``M_TRIM_THRESHOLD``), so the
    next step reuses them without page faults. Returns whether it was applied (elsewhere,
    nothing changes)."""
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, KEPT_BYTES))
