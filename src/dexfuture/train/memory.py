"""Process-wide allocator tuning for CPU training.

PyTorch allocates every large activation afresh on each forward and backward; with glibc's defaults, large
blocks are mmapped and returned to the OS when freed, so each step pays a page fault plus zeroing per page
(on the 2-core VM this project is developed on, a bf16 fwd+bwd of the per-link transformer at batch 1024
took 1025 ms with the default allocator and 666 ms when freed memory is kept; ``benchmarks/ppo.py``).
"""

from __future__ import annotations

import ctypes

_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4  # glibc mallopt parameters (malloc.h)


def retain_freed_memory() -> bool:
    """Keep freed heap memory in the process for reuse (no mmap for large blocks, no trimming): resident
    memory then stays at its peak. glibc only; returns whether it took effect. It cannot be undone."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    return bool(libc.mallopt(_M_MMAP_MAX, 0)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))
