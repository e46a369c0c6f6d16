"""Keep freed memory for reuse (glibc): every ``ragno`` command does this before it starts.

PyTorch's CPU allocator takes each tensor from ``malloc`` and gives it back on free. glibc serves a
request over its mmap threshold (128 KiB, rising with what is freed) with fresh pages from the kernel
and returns the top of the heap once 128 KiB of it are free, so a network that makes and drops the
same few-MiB maps in every forward pays a page fault per 4 KiB page of them on every call. Raising
the mmap threshold to 32 MiB (glibc's ceiling) and the trim threshold to 1 GiB keeps that memory in
the process for the next call. Measured on this 2-core VM, one thread, `ragno bench model model=cam_few
scale=cpu` (best of alternating runs): full frame 0.060 -> 0.053 s, training step 0.115 -> 0.110 s;
the trim threshold alone made both 2x slower (it stops the threshold's own rise), so both are set.
The price is a resident size that stays at the peak instead of shrinking between steps.

``RAGNO_MALLOC=default`` leaves the allocator as it is. Elsewhere than glibc (macOS, musl) nothing happens.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameter numbers (malloc.h)
M_MMAP_THRESHOLD = -3
TRIM_BYTES = 1 << 30
MMAP_BYTES = 32 << 20  # glibc's largest mmap threshold on 64-bit (HEAP_MAX_SIZE / 2)


def tune_malloc() -> bool:
    """Set glibc's trim and mmap thresholds (module docstring); True when both were set."""
    if os.environ.get("RAGNO_MALLOC", "").strip().lower() == "default" or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_BYTES)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_BYTES))
