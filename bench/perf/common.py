"""Timing helpers shared by every benchmark: medians over repeats, and the machine's GEMM peak in the same run."""
from __future__ import annotations

import statistics
import time

import torch


def sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def median_ms(fn, reps: int = 5, warmup: int = 1, device="cpu") -> float:
    """Median wall time of ``fn()`` in milliseconds (a shared machine is noisy: never quote a single time)."""
    for _ in range(warmup):
        fn()
    sync(device)
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        sync(device)
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def gemm_peak_gflops(device="cpu", n: int = 4096, reps: int = 3, dtype=torch.float32) -> float:
    """Achieved GFLOP/s of an n×n matmul: the practical ceiling the other rows are compared with."""
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    ms = median_ms(lambda: a @ b, reps=reps, warmup=1, device=device)
    return 2 * n**3 / (ms * 1e-3) / 1e9


def single_threaded(group: str, make_rows) -> list[dict]:
    """``make_rows()`` on one torch thread (the threads restored after), each row tagged with ``group`` and the
    group's elapsed time."""
    started = time.perf_counter()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rows = [{"group": group, **row} for row in make_rows()]
    finally:
        torch.set_num_threads(threads)
    for row in rows:
        row.setdefault("elapsed_s", time.perf_counter() - started)
    return rows
