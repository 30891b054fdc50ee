"""Timing helpers shared by every benchmark: medians over repeats, and the machine's GEMM peak in the same run."""
from __future__ import annotations

import statistics
import time

import torch
from tensordict import TensorDict
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry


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


def _cell(value) -> str:
    if isinstance(value, float):
        return f"{value:,.3g}" if abs(value) < 100 else f"{value:,.0f}"
    return "" if value is None else str(value)


def markdown_table(rows: list[dict], skip: tuple[str, ...] = ("group", "elapsed_s")) -> list[str]:
    """Rows of a benchmark as a Markdown table: every column any row has (but ``skip``), in first-seen order."""
    columns = []
    for row in rows:
        columns += [k for k in row if k not in columns and k not in skip]
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_cell(row.get(c)) for c in columns) + " |" for row in rows]
    return lines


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


class MatmulFlops(TorchDispatchMode):
    """Counts FLOPs of every op torch's flop counter knows (mm/addmm/bmm/baddbmm/conv/...), with torch's formulas.
    (``FlopCounterMode`` itself trips over TensorDict parameter swaps in its module tracker.)"""

    def __init__(self):
        super().__init__()
        self.flops = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        packet = func._overloadpacket
        if packet in flop_registry:
            self.flops += flop_registry[packet](*args, **kwargs, out_val=out)
        return out


def synthetic_transitions(n: int, episode_length: int = 900) -> TensorDict:
    """``n`` random transitions in episodes of ``episode_length``, with the keys the goal samplers read (the cost of
    the updates does not depend on the data)."""
    index = torch.arange(n)
    episode = index // episode_length
    end = torch.clamp((episode + 1) * episode_length - 1, max=n - 1)
    return TensorDict({"observation": torch.randn(n, 4), "action": torch.rand(n, 2) * 2 - 1,
                       "next": {"observation": torch.randn(n, 4), "done": (index == end).unsqueeze(-1)},
                       "episode": episode, "step": index - episode * episode_length, "episode_end": end},
                      batch_size=[n])
