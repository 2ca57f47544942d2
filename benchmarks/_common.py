"""Helpers shared by the benchmark scripts: thread control, timing, matmul peak."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch

__all__ = ["matmul_peak_gflops", "set_threads", "sync", "time_fn"]


def set_threads(threads: int) -> int:
    """Set ``torch.set_num_threads`` explicitly and return the value now in effect."""
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    torch.set_num_threads(int(threads))
    return torch.get_num_threads()


def sync(device: torch.device | str) -> None:
    """Wait for queued kernels on ``device`` (no-op on CPU)."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def time_fn(
    fn: Callable[[], object],
    *,
    repeats: int = 20,
    warmup: int = 3,
    device: torch.device | str = "cpu",
    inner: int = 1,
) -> tuple[float, float]:
    """Median and minimum seconds per call of ``fn`` (``inner`` calls per sample).

    Args:
        fn: the callable, run without arguments.
        repeats: timed samples.
        warmup: untimed calls first.
        device: device to synchronise before reading the clock.
        inner: calls per timed sample (for very short calls).
    """
    for _ in range(warmup):
        fn()
    sync(device)
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        sync(device)
        samples.append((time.perf_counter() - t0) / inner)
    return statistics.median(samples), min(samples)


def matmul_peak_gflops(
    n: int = 1024,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
    repeats: int = 10,
) -> tuple[float, float]:
    """Measured ``torch.mm`` throughput on ``n x n`` matrices, in GFLOP/s (median, best).

    Uses the thread count currently set (see :func:`set_threads`). The best
    figure is the ceiling to compare model FLOP rates against
    (docs/method.md, "Compute cost": about 300 GFLOP/s fp32 on the 2-vCPU reference VM).
    """
    a = torch.randn(n, n, dtype=dtype, device=device)
    b = torch.randn(n, n, dtype=dtype, device=device)
    out = torch.empty(n, n, dtype=dtype, device=device)
    med, best = time_fn(
        lambda: torch.mm(a, b, out=out), repeats=repeats, warmup=2, device=device
    )
    flop = 2.0 * n**3
    return flop / med / 1e9, flop / best / 1e9
