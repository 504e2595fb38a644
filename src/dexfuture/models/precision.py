"""Compute precision of the learned parts: ``"fp32"``, ``"bf16"`` or ``"auto"`` (bf16 where the CPU runs it
natively, else fp32).

bf16 pays only on hardware with bf16 matrix units (AMX, AVX512-BF16, GPUs): on a Xeon with AMX a
4096×1024×1024 bf16 matmul ran 8× faster than fp32 (2,386 vs 291 GFLOP/s on 2 cores), while on an
AVX2-only CPU (an AMD EPYC core without AVX512) PyTorch emulated a 2048×1024×1024 one at ~1 GFLOP/s
against 166 in fp32 — the whole closed loop then ran 80× slower. ``auto`` measures once per process which
is faster on this machine (a 256³ matmul in each, a few ms) and picks that one; ``fp32`` / ``bf16`` are
taken as asked.
"""

from __future__ import annotations

import functools
import time

import torch

PRECISION_CHOICES = ("auto", "fp32", "bf16")


@functools.cache
def native_bf16() -> bool:
    """Whether a bf16 matmul on this CPU is at least as fast as the fp32 one (measured once per process)."""
    seconds = {}
    for dtype in (torch.float32, torch.bfloat16):
        a = torch.ones(256, 256, dtype=dtype)
        a @ a  # warm-up (kernel selection)
        t0 = time.perf_counter()
        for _ in range(3):
            a @ a
        seconds[dtype] = time.perf_counter() - t0
    return seconds[torch.bfloat16] <= seconds[torch.float32]


def resolve_precision(precision: str) -> str:
    """``"auto"`` → ``"bf16"`` where :func:`native_bf16`, else ``"fp32"``; ``"fp32"``/``"bf16"`` unchanged."""
    if precision not in PRECISION_CHOICES:
        raise ValueError(f"precision: expected one of {', '.join(PRECISION_CHOICES)}, got {precision!r}")
    if precision == "auto":
        return "bf16" if native_bf16() else "fp32"
    return precision
